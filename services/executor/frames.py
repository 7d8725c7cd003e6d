"""World frame <-> the UR controller's base frame, quaternions <-> UR rotation vectors.

The project's poses are world-frame positions with (x, y, z, w) quaternions. The controller speaks poses
``[x, y, z, rx, ry, rz]`` in its Base frame (the DH frame 0 of the arm, which is where the robot stands and how it is
turned in the cell: ``shared.sim.cell.ROBOT_BASE`` / ``ROBOT_BASE_YAW`` unless the config says otherwise), with the
orientation as a rotation vector (axis * angle, radians). The TCP must be configured on the controller as the
twin's TCP (``[executor.rtde] tcp_offset``, by default the twin's flange -> TCP offset), so that a TCP pose means the
same point in both.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from shared.geometry import (
    invert,
    matrix_to_quat,
    pose_matrix,
    quat_from_yaw,
    quat_to_rotvec,
    rotvec_to_quat,
)


def continuous_rotvec(r: np.ndarray, previous: np.ndarray | None) -> np.ndarray:
    """The rotation vector of the same rotation nearest ``previous``.

    Near 180 degrees a rotation has two vectors (r and r - 2*pi*r/|r|); a sequence of servo targets should not jump
    between them (the controller would see a sign flip of the whole vector).
    """
    if previous is None:
        return r
    angle = float(np.linalg.norm(r))
    if angle < 1e-12:
        return r
    other = r - r / angle * 2 * math.pi
    return other if np.linalg.norm(other - previous) < np.linalg.norm(r - previous) else r


class BaseFrame:
    """The robot base's pose in the world; converts TCP poses both ways."""

    def __init__(self, position: Sequence[float], yaw: float) -> None:
        self.world_base = pose_matrix(position, quat_from_yaw(yaw))
        self.base_world = invert(self.world_base)

    def to_ur(
        self, position: Sequence[float] | np.ndarray, orientation: Sequence[float] | np.ndarray
    ) -> np.ndarray:
        t = self.base_world @ pose_matrix(position, orientation)
        return np.concatenate([t[:3, 3], quat_to_rotvec(matrix_to_quat(t[:3, :3]))])

    def to_ur_path(self, positions: np.ndarray, orientations: np.ndarray) -> np.ndarray:
        """(n, 6) UR poses with a continuous rotation vector."""
        out = np.empty((len(positions), 6))
        previous: np.ndarray | None = None
        for i, (p, q) in enumerate(zip(positions, orientations, strict=True)):
            pose = self.to_ur(p, q)
            pose[3:] = continuous_rotvec(pose[3:], previous)
            previous = pose[3:]
            out[i] = pose
        return out

    def to_world(self, pose: Sequence[float] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pose = np.asarray(pose, dtype=np.float64)
        t = self.world_base @ pose_matrix(pose[:3], rotvec_to_quat(pose[3:6]))
        return t[:3, 3].copy(), matrix_to_quat(t[:3, :3])
