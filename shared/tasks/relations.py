"""The orientation relationship of a stage (paper §III-C, Fig. 4): what it means geometrically, and what is true.

The evaluator judges the relationship from the object axes drawn in the views and answers it in a small
vocabulary (``OrientationRelation``: an ``align`` of two horizontal axes, or a ``tilt`` toward the reference).
``object_orientation`` is the geometric conversion the twin applies: the relation, read in the current state,
gives the held object's target W_R_O*; the rigid transfer of Eq. 4 (``shared.geometry.rigid_transfer``) turns it
into the end-effector's W_R_E*.

``true_relation`` is the relation that is right, from the task file's ground truth (the stage's ``yaw_offset_deg``,
its route, its ``tilt_deg``) and the true state: privileged. Only the oracle evaluator, the scripted reference
solutions and tests use it; the loop never does.
"""

from __future__ import annotations

import math

import numpy as np

from shared.errors import TaskError
from shared.geometry import quat_from_yaw, quat_multiply, quat_to_matrix, wrap_angle, yaw_of
from shared.messages import AXIS_ANGLE_DEG, OrientationRelation, SceneSpec, TwinState
from shared.tasks.goals import stage_goal, tilted
from shared.tasks.poses import body_pose
from shared.tasks.spec import TaskSpec

_BY_ANGLE = {round(angle) % 360: axis for axis, angle in AXIS_ANGLE_DEG.items()}


def axis_at(angle_deg: float) -> str:
    """The horizontal axis name (``+x``, ``+y``, ``-x``, ``-y``) nearest to ``angle_deg`` about a body's z axis."""
    return _BY_ANGLE[(round(angle_deg / 90.0) * 90) % 360]


def _horizontal(vector: np.ndarray) -> np.ndarray:
    flat = np.array([vector[0], vector[1], 0.0])
    norm = float(np.linalg.norm(flat))
    if norm < 1e-6:
        raise TaskError("an align relation needs horizontal axes (the body lies on its side)")
    return flat / norm


def _axis_vector(axis: str) -> np.ndarray:
    angle = math.radians(AXIS_ANGLE_DEG[axis])
    return np.array([math.cos(angle), math.sin(angle), 0.0])


def object_orientation(
    relation: OrientationRelation, task: TaskSpec, stage_index: int, scene: SceneSpec, state: TwinState
) -> np.ndarray:
    """W_R_O*: the held object's orientation that satisfies ``relation`` in ``state`` (the twin's conversion).

    align: the object turned about the vertical until its ``object_axis`` points the way the reference's
    ``target_axis`` does (its tilt kept); tilt: the object's z axis tipped ``tilt_deg`` from upright toward the
    reference by the smallest rotation from where it is. The reference is the stage's target.
    """
    stage = task.stages[stage_index]
    reference = stage.required_target()
    position, orientation = body_pose(scene, state, stage.object)
    ref_position, ref_orientation = body_pose(scene, state, reference)
    if relation.kind == "tilt":
        toward = ref_position[:2] - position[:2]
        distance = float(np.linalg.norm(toward))
        u = toward / distance if distance > 1e-6 else np.array([1.0, 0.0])
        return tilted(orientation, np.array([u[0], u[1], 0.0]), math.radians(float(relation.tilt_deg or 0.0)))
    if relation.object_axis is None or relation.target_axis is None:  # the message's validation requires both
        raise TaskError("an align relation without its axes")
    now = _horizontal(quat_to_matrix(orientation) @ _axis_vector(relation.object_axis))
    wanted = _horizontal(quat_to_matrix(ref_orientation) @ _axis_vector(relation.target_axis))
    turn = math.atan2(float(now[0] * wanted[1] - now[1] * wanted[0]), float(now @ wanted))
    return quat_multiply(quat_from_yaw(turn), orientation)


def true_relation(
    task: TaskSpec, stage_index: int, scene: SceneSpec, state: TwinState
) -> OrientationRelation | None:
    """The relation that is right in ``state`` (privileged: the task file's truth), None where the stage asks none.

    align: the goal orientation's yaw relative to the reference, as the object's +x along the reference's axis at
    that angle; the goal is already the symmetric equivalent nearest to the object's current yaw, so the relation
    asks for the smallest turn that works. tilt: the stage's tilt.
    """
    stage = task.stages[stage_index]
    if stage.relation is None:
        return None
    if stage.relation == "tilt":
        return OrientationRelation(kind="tilt", tilt_deg=stage.tilt_deg)
    goal = stage_goal(task, stage_index, scene, state)
    if goal.object_orientation is None:
        return None
    _, ref_orientation = body_pose(scene, state, stage.required_target())
    offset = math.degrees(wrap_angle(yaw_of(goal.object_orientation) - yaw_of(ref_orientation)))
    return OrientationRelation(kind="align", object_axis="+x", target_axis=axis_at(offset))  # type: ignore[arg-type]
