"""What a perfect evaluator answers for the global signals (gripper, stage transition, completion).

Privileged: it reads the task's stage semantics and the true state. Only the oracle evaluator uses it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.evaluator.costmap import body_prisms, gripper_prisms, pads_clear
from shared.geometry import matrix_pose, pose_matrix, quat_angle
from shared.messages import Gripper, SceneSpec, TwinState
from shared.sim import ur5e
from shared.sim.shapes import grip_distance
from shared.tasks import GRASP_REACH, StageGoal, TaskSpec, body_pose, body_spec

GRASP_MARGIN = 0.004  # metres inside the jaw's reach before a careful evaluator calls "close"
RELEASE_DROP = 0.03  # metres above its goal a carried body may be released from (it drops onto its support)
RELEASE_BELOW = 0.01  # metres below its goal it may be released at (pressed onto its support)
POUR_ANGLE_TOLERANCE = math.radians(8.0)


@dataclass(frozen=True)
class PredictedSignals:
    gripper: Gripper
    stage_transition: bool
    task_complete: bool


def predict_signals(
    task: TaskSpec,
    stage_index: int,
    scene: SceneSpec,
    state: TwinState,
    goal: StageGoal,
    end_position: np.ndarray,
    end_orientation: np.ndarray,
) -> PredictedSignals:
    """The signals that are right if the TCP ends at this pose: what a perfect evaluator would answer.

    Grasp stages close when the object is clearly between the fingers (a margin inside the jaw's reach, and no
    finger pad on it), and first reopen a jaw that closed on nothing; place-like stages open when the carried body would be released where the
    task counts as done (a short drop onto the support is fine); pull opens once the link is drawn far enough;
    carry moves on at the hover pose and pour once the tilt is reached. The last stage's transition is the
    completion signal.
    """
    spec = task.stages[stage_index]
    last = stage_index == len(task.stages) - 1
    done = PredictedSignals(gripper="none", stage_transition=not last, task_complete=last)
    nothing = PredictedSignals(gripper="none", stage_transition=False, task_complete=False)
    if spec.kind == "grasp":
        if state.attached is None and state.gripper_closed:
            return PredictedSignals(gripper="open", stage_transition=False, task_complete=False)
        position, orientation = body_pose(scene, state, spec.object)
        body = body_spec(scene, spec.object)
        distance = grip_distance(body, position, orientation, end_position)
        # The object must be between the open fingers, not under one: a pad resting on a rim is allowed contact
        # in the twin but pushes the object away in the world (observed: a cup shoved 4 mm, the grasp missed).
        pads = gripper_prisms(end_position, end_orientation, ur5e.MAX_OPENING, palm=False)
        around = pads_clear(pads, body_prisms(body, position, orientation))
        if state.attached is None and distance <= GRASP_REACH - GRASP_MARGIN and around:
            return PredictedSignals("close", done.stage_transition, done.task_complete)
        return nothing
    if state.attached != spec.object or state.grasp is None or goal.object_position is None:
        return nothing
    world_tcp = pose_matrix(end_position, end_orientation)
    object_at = world_tcp @ pose_matrix(state.grasp.position, state.grasp.orientation)
    offset = object_at[:3, 3] - goal.object_position
    if spec.kind == "pull":
        if float(np.linalg.norm(offset)) <= 0.01:
            return PredictedSignals("open", done.stage_transition, done.task_complete)
        return nothing
    if spec.kind in ("carry", "pour"):
        close = float(np.linalg.norm(offset)) <= 0.02
        if spec.kind == "pour":  # a pour's goal always has the tilted orientation
            tilt = goal.object_orientation
            close = (
                close
                and tilt is not None
                and quat_angle(matrix_pose(object_at)[1], tilt) <= POUR_ANGLE_TOLERANCE
            )
        return done if close else nothing
    if goal.gripper != "open":  # a route's intermediate via point
        return nothing
    tolerance = spec.release_tolerance
    if float(np.linalg.norm(offset[:2])) <= tolerance and -RELEASE_BELOW <= float(offset[2]) <= RELEASE_DROP:
        if goal.object_orientation is not None:
            error = quat_angle(matrix_pose(object_at)[1], goal.object_orientation)
            if error > math.radians(6.0):
                return nothing
        return PredictedSignals("open", done.stage_transition, done.task_complete)
    return nothing
