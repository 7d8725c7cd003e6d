"""Geometry helpers: quaternions (x, y, z, w), SLERP, segment interpolation, rigid transfer (paper Eq. 4).

Pure numpy, no simulator: the twin, the render farm, the oracle and the executor all use these, so the interpolated
waypoints and orientations a candidate is filtered, drawn, validated and executed with are computed once, one way.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

ArrayLike = Sequence[float] | np.ndarray


def normalize(q: ArrayLike) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q)
    if not n > 1e-12:
        raise ValueError("zero quaternion")
    return q / n


def quat_multiply(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def quat_conjugate(q: ArrayLike) -> np.ndarray:
    x, y, z, w = q
    return np.array([-x, -y, -z, w])


def quat_to_matrix(q: ArrayLike) -> np.ndarray:
    x, y, z, w = normalize(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    r = np.asarray(r, dtype=np.float64)
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0:
        s = math.sqrt(trace + 1.0) * 2
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s]
    q = normalize(q)
    return q if q[3] >= 0 else -q


def quat_from_axis_angle(axis: ArrayLike, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    s = math.sin(angle / 2)
    return np.array([axis[0] * s, axis[1] * s, axis[2] * s, math.cos(angle / 2)])


def quat_to_rotvec(q: ArrayLike) -> np.ndarray:
    """(x, y, z, w) -> rotation vector (axis times angle, radians; UR's pose orientation), angle in [0, pi]."""
    x, y, z, w = normalize(q)
    if w < 0:  # same rotation; take the short angle
        x, y, z, w = -x, -y, -z, -w
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-15:
        return np.zeros(3)
    angle = 2.0 * math.atan2(s, w)
    return np.array([x, y, z]) / s * angle


def rotvec_to_quat(r: ArrayLike) -> np.ndarray:
    """Rotation vector (axis times angle, radians) -> (x, y, z, w)."""
    r = np.asarray(r, dtype=np.float64)
    angle = float(np.linalg.norm(r))
    if angle < 1e-15:
        return np.array([0.0, 0.0, 0.0, 1.0])
    return quat_from_axis_angle(r / angle, angle)


def quat_from_yaw(yaw: float) -> np.ndarray:
    return quat_from_axis_angle((0.0, 0.0, 1.0), yaw)


def yaw_of(q: ArrayLike) -> float:
    """Heading of the body x axis projected on the horizontal plane."""
    r = quat_to_matrix(q)
    return math.atan2(r[1, 0], r[0, 0])


def quat_angle(a: ArrayLike, b: ArrayLike) -> float:
    """Rotation angle between two orientations, in [0, pi]."""
    d = abs(float(np.dot(normalize(a), normalize(b))))
    return 2.0 * math.acos(min(1.0, d))


def wrap_angle(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def slerp(a: ArrayLike, b: ArrayLike, t: float) -> np.ndarray:
    return slerp_many(a, b, np.array([t]))[0]


def interpolate_segment(
    start: ArrayLike,
    end: ArrayLike,
    spacing: float,
    start_orientation: ArrayLike,
    end_orientation: ArrayLike | None,
    max_angle: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Linear waypoints from ``start`` to ``end`` at most ``spacing`` apart (both ends included), with orientations.

    Ordinary motion keeps ``start_orientation``; with ``end_orientation`` the orientation is SLERPed along the
    segment so that it is reached at the endpoint (paper §III-C). With ``max_angle`` (radians) consecutive
    orientations also turn by at most that much, so a turn in place (a pour) gets waypoints too.
    """
    start = np.asarray(start, dtype=np.float64)
    end = np.asarray(end, dtype=np.float64)
    if spacing <= 0:
        raise ValueError("spacing must be > 0")
    length = float(np.linalg.norm(end - start))
    count = max(2, math.ceil(length / spacing) + 1)
    if max_angle is not None and end_orientation is not None:
        count = max(count, math.ceil(quat_angle(start_orientation, end_orientation) / max_angle) + 1)
    t = np.linspace(0.0, 1.0, count)
    waypoints = start[None, :] + t[:, None] * (end - start)[None, :]
    q0 = normalize(start_orientation)
    if end_orientation is None:
        orientations = np.repeat(q0[None, :], count, axis=0)
    else:
        orientations = slerp_many(q0, end_orientation, t)
    return waypoints, orientations


def slerp_many(a: ArrayLike, b: ArrayLike, t: np.ndarray) -> np.ndarray:
    """``slerp(a, b, t_i)`` for every t_i at once, (len(t), 4)."""
    a = normalize(a)
    b = normalize(b)
    dot = float(np.dot(a, b))
    if dot < 0.0:  # take the short way round
        b = -b
        dot = -dot
    t = np.asarray(t, dtype=np.float64)[:, None]
    if dot > 0.9995:
        out = a[None, :] + t * (b - a)[None, :]
        return out / np.linalg.norm(out, axis=1, keepdims=True)
    theta = math.acos(dot)
    return (np.sin((1 - t) * theta) * a[None, :] + np.sin(t * theta) * b[None, :]) / math.sin(theta)


def quats_to_matrices(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) of unit quaternions (n, 4)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1),
        ],
        axis=1,
    )


def pose_matrices(positions: ArrayLike, orientations: ArrayLike) -> np.ndarray:
    """4x4 matrices (n, 4, 4) of n positions (n, 3) and unit quaternions (n, 4)."""
    positions = np.asarray(positions, dtype=np.float64)
    out = np.zeros((len(positions), 4, 4))
    out[:, :3, :3] = quats_to_matrices(orientations)
    out[:, :3, 3] = positions
    out[:, 3, 3] = 1.0
    return out


def pose_matrix(position: ArrayLike, orientation: ArrayLike) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = quat_to_matrix(orientation)
    t[:3, 3] = position
    return t


def matrix_pose(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return t[:3, 3].copy(), matrix_to_quat(t[:3, :3])


def invert(t: np.ndarray) -> np.ndarray:
    inv = np.eye(4)
    inv[:3, :3] = t[:3, :3].T
    inv[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return inv


def rigid_transfer(world_object_target: ArrayLike, object_in_ee: ArrayLike) -> np.ndarray:
    """Paper Eq. 4: W_R_E* = W_R_O* · O_R_E, with O_R_E fixed by a non-slipping grasp.

    ``object_in_ee`` is the object's orientation in the end-effector frame (E_R_O), as the twin records it at grasp
    time, so O_R_E is its inverse.
    """
    o_r_e = quat_conjugate(normalize(object_in_ee))
    return normalize(quat_multiply(normalize(world_object_target), o_r_e))


def densify(points: np.ndarray, spacing: float) -> np.ndarray:
    """The polyline through ``points`` resampled so that consecutive points are at most ``spacing`` apart: every
    original point kept, each gap cut into equal pieces (vectorised: it runs for every path of every view)."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 2:
        return points.copy()
    gaps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    counts = np.maximum(1, np.ceil(gaps / spacing).astype(np.int64))
    piece = np.repeat(np.arange(len(gaps)), counts)
    k = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts) + 1
    a, b = points[piece], points[piece + 1]
    return np.vstack([points[:1], a + (b - a) * (k / counts[piece])[:, None]])


def path_length(points: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1))) if len(points) > 1 else 0.0
