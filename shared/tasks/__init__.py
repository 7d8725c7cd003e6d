"""Tasks: scene files in ``configs/tasks/<name>.toml``, seeded resets, semantic stages, success predicates.

A task file declares its objects (geometry, mass, friction, colour, reset ranges), optional particles (a liquid),
its instruction, its semantic stages (what each stage must achieve, which body is the intended contact, which
orientation relation is active) and the success predicates judged on a world state. The twin, the oracle
evaluator, the control loop and the simulated world all read the same file through this package; the file format is
documented in ``configs/tasks/README.md``.

    objects   the objects and their geometry          stages   the semantic stages
    success   predicates, each judging itself         spec     TaskSpec and its seeded reset
    loading   reading and caching task files          goals    where a stage wants the TCP, from the state
    poses     pose look-up, yaw symmetry, joints     relations the orientation relationship: meaning, truth
"""

from shared.tasks.goals import (
    StageGoal,
    grasp_axis,
    grasp_orientation,
    route_heading,
    route_progress,
    stage_goal,
    tilted,
)
from shared.tasks.loading import load_task, load_task_file, task_names
from shared.tasks.objects import (
    GRASP_REACH,
    TASKS_DIR,
    BinObject,
    BoardObject,
    CupObject,
    DrawerObject,
    MazeObject,
    ObjectBase,
)
from shared.tasks.poses import (
    Poses,
    body_pose,
    body_spec,
    joint_axis,
    joint_from_pose,
    joint_position,
    state_poses,
)
from shared.tasks.relations import object_orientation, true_relation
from shared.tasks.spec import TaskSpec, home_joints
from shared.tasks.stages import StageKind, StageSpec
from shared.tasks.success import Observed, succeeded, succeeded_in_state

__all__ = [
    "GRASP_REACH",
    "TASKS_DIR",
    "BinObject",
    "BoardObject",
    "CupObject",
    "DrawerObject",
    "MazeObject",
    "ObjectBase",
    "Observed",
    "Poses",
    "StageGoal",
    "StageKind",
    "StageSpec",
    "TaskSpec",
    "body_pose",
    "body_spec",
    "grasp_axis",
    "grasp_orientation",
    "home_joints",
    "joint_axis",
    "joint_from_pose",
    "joint_position",
    "load_task",
    "load_task_file",
    "object_orientation",
    "route_heading",
    "route_progress",
    "stage_goal",
    "state_poses",
    "succeeded",
    "succeeded_in_state",
    "task_names",
    "tilted",
    "true_relation",
]
