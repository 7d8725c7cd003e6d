"""Where a task's bodies are and how they may turn: pose look-up, yaw symmetry, articulated joint positions.

A pose is looked up in the state where the body moves and in the scene where it is a fixture. Used by the stage
goals (``shared.tasks.goals``) and the success predicates (``shared.tasks.success``) alike.
"""

from __future__ import annotations

import math

import numpy as np

from shared.errors import TaskError
from shared.geometry import pose_matrix, quat_to_matrix
from shared.messages import BodySpec, JointSpec, SceneSpec, TwinState
from shared.tasks.objects import TaskObjects

Poses = dict[str, tuple[np.ndarray, np.ndarray]]  # body name -> (position, quaternion)


def body_spec(scene: SceneSpec, name: str) -> BodySpec:
    for body in scene.bodies:
        if body.name == name:
            return body
    raise TaskError(f"scene has no body {name!r}")


def body_pose(scene: SceneSpec, state: TwinState, name: str) -> tuple[np.ndarray, np.ndarray]:
    """A body's pose: from the state where it moves, from the scene where it is a fixture."""
    for body in state.bodies:
        if body.name == name:
            return np.array(body.position), np.array(body.orientation)
    spec = body_spec(scene, name)
    return np.array(spec.pose.position), np.array(spec.pose.orientation)


def pose_in(scene: SceneSpec, poses: Poses, name: str) -> tuple[np.ndarray, np.ndarray]:
    """A body's pose from observed ``poses`` (a world's report), falling back to the scene for fixtures."""
    if name in poses:
        return poses[name]
    spec = body_spec(scene, name)
    return np.array(spec.pose.position), np.array(spec.pose.orientation)


def state_poses(state: TwinState) -> Poses:
    return {b.name: (np.array(b.position), np.array(b.orientation)) for b in state.bodies}


def nearest_equivalent_yaw(desired: float, current: float, period: float | None) -> float:
    """The yaw equivalent to ``desired`` under ``period`` that is nearest ``current`` (None: any yaw is)."""
    if period is None:
        return current
    k = round((current - desired) / period)
    return desired + k * period


def yaw_period(task: TaskObjects, spec: BodySpec) -> float | None:
    """The yaw period under which a body looks the same (None: every yaw, round things)."""
    obj = task.object(spec.name)
    if obj is not None:
        return obj.symmetry()
    if spec.shape == "box" and abs(spec.size[0] - spec.size[1]) < 1e-6:
        return math.pi / 2
    return math.pi if spec.shape in ("box", "mesh", "compound") else None


def _joint(spec: BodySpec) -> JointSpec:
    if spec.joint is None:
        raise TaskError(f"body {spec.name!r} is not an articulated link (it has no joint)")
    return spec.joint


def joint_position(state: TwinState, name: str) -> float:
    for body in state.bodies:
        if body.name == name and body.joint is not None:
            return body.joint
    raise TaskError(f"state has no joint position for {name!r}")


def joint_axis(scene: SceneSpec, poses: Poses, name: str) -> np.ndarray:
    """An articulated link's joint axis in the world (its parent may have moved)."""
    joint = _joint(body_spec(scene, name))
    parent = poses.get(joint.parent)
    orientation = (
        parent[1] if parent is not None else np.array(body_spec(scene, joint.parent).pose.orientation)
    )
    axis = quat_to_matrix(orientation) @ np.asarray(joint.axis, dtype=np.float64)
    return axis / np.linalg.norm(axis)


def joint_from_pose(scene: SceneSpec, poses: Poses, name: str) -> float:
    """An articulated link's joint position from its world pose (the executor's world reports poses only)."""
    joint = _joint(body_spec(scene, name))
    parent = body_spec(scene, joint.parent)
    parent_pose = poses.get(joint.parent, (np.array(parent.pose.position), np.array(parent.pose.orientation)))
    closed = pose_matrix(*parent_pose) @ pose_matrix(joint.origin.position, joint.origin.orientation)
    return float((poses[name][0] - closed[:3, 3]) @ joint_axis(scene, poses, name))
