"""The UR5e: Universal Robots' published DH table, forward kinematics, analytic IK and a URDF built from the table.

The URDF is generated from the same DH rows the FK uses (joint i+1's origin in link i is ``xyz=(a_i, 0, d_i)``,
``rpy=(alpha_i, 0, 0)``), so PyBullet's link frames, ``fk`` and ``ur_analytic_ik`` agree by construction (tested to
1e-6 m). Visual and collision geometry are primitives along the DH offsets: cheap to render and to collide.
The gripper is a two-finger parallel jaw on the flange; the TCP sits between the finger pads.
"""

from __future__ import annotations

import functools
import math
import os
import tempfile
from pathlib import Path
from typing import NamedTuple

import numpy as np
import ur_analytic_ik

from shared.geometry import invert, matrix_pose, pose_matrix

# Universal Robots' published DH parameters for the UR5e (docs/robot.md).
DH_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
DH_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
# +-360 deg on every joint; the elbow limited to +-180 deg as in the ROS description (self-collision).
JOINT_LOWER = np.array([-2 * math.pi, -2 * math.pi, -math.pi, -2 * math.pi, -2 * math.pi, -2 * math.pi])
JOINT_UPPER = -JOINT_LOWER
MAX_JOINT_SPEED = math.pi  # rad/s (180 deg/s)
JOINT_EFFORT = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)
LINK_MASS = (3.761, 8.058, 2.846, 1.37, 1.3, 0.365)
JOINT_NAMES = tuple(f"joint_{i + 1}" for i in range(6))

# Gripper on the flange (flange frame: z out of the tool plate).
PALM_DEPTH = 0.05  # palm block from the flange
FINGER_LENGTH = 0.085  # from the palm to the fingertips
TCP_OFFSET = 0.12  # flange -> TCP along z: between the finger pads, 15 mm above the fingertips
MAX_OPENING = 0.085  # jaw opening, metres
FINGER_THICKNESS = 0.012
FINGERTIP_BELOW_TCP = PALM_DEPTH + FINGER_LENGTH - TCP_OFFSET


def dh_transform(a: float, d: float, alpha: float, theta: float) -> np.ndarray:
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def fk_flange(q: np.ndarray | list[float]) -> np.ndarray:
    """Base -> flange (DH frame 6) as a 4x4 matrix."""
    t = np.eye(4)
    for i in range(6):
        t = t @ dh_transform(DH_A[i], DH_D[i], DH_ALPHA[i], float(q[i]))
    return t


FLANGE_TO_TCP = np.eye(4)
FLANGE_TO_TCP[2, 3] = TCP_OFFSET
TCP_TO_FLANGE = invert(FLANGE_TO_TCP)


_TWO_PI = 2 * math.pi
_IK_WEIGHTS = np.array([2.0, 2.0, 1.5, 1.0, 1.0, 0.5])


def _wrap(angles: np.ndarray) -> np.ndarray:
    return (angles + math.pi) % _TWO_PI - math.pi


def _dh_batch(a: float, d: float, alpha: float, theta: np.ndarray) -> np.ndarray:
    """``dh_transform`` for an array of joint angles: (...,) -> (..., 4, 4)."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), math.cos(alpha), math.sin(alpha)
    m = np.zeros((*theta.shape, 4, 4))
    m[..., 0, 0], m[..., 0, 1], m[..., 0, 2], m[..., 0, 3] = ct, -st * ca, st * sa, a * ct
    m[..., 1, 0], m[..., 1, 1], m[..., 1, 2], m[..., 1, 3] = st, ct * ca, -ct * sa, a * st
    m[..., 2, 1], m[..., 2, 2], m[..., 2, 3] = sa, ca, d
    m[..., 3, 3] = 1.0
    return m


def _invert_batch(m: np.ndarray) -> np.ndarray:
    out = np.zeros_like(m)
    rotation_t = np.swapaxes(m[..., :3, :3], -1, -2)
    out[..., :3, :3] = rotation_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rotation_t, m[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


_BRANCH = np.array([1.0, -1.0])


def ik_solutions_batch(flange: np.ndarray) -> np.ndarray:
    """All eight closed-form IK solutions of many base -> flange poses at once: (n, 4, 4) -> (n, 8, 6), in
    [-pi, pi], a row of NaN where a branch does not reach the pose.

    The same closed form ``ur_analytic_ik`` solves one pose at a time, in array operations over every pose and
    branch: the filter asks for whole segments of every candidate, and one call per waypoint costs ~30 us of which
    the arithmetic is a fraction (``tests/test_kinematics.py`` checks the two give the same solution sets).
    Derivation on the DH table above: the shoulder angle puts the wrist centre at the shoulder offset d4 off the
    arm's plane; joint 2's axis seen from the flange, (s5 c6, -s5 s6, c5), gives the wrist angles; the planar
    two-link arm (a2, a3) in frame 1 gives the elbow and shoulder lift, and the plane's total angle the wrist 1.
    A wrist singularity (s5 = 0) leaves joint 6 free: it is set to 0 there.
    """
    flange = np.asarray(flange, dtype=np.float64)
    r, p = flange[:, :3, :3], flange[:, :3, 3]
    a2, a3, d4, d6 = DH_A[1], DH_A[2], DH_D[3], DH_D[5]
    with np.errstate(invalid="ignore", divide="ignore"):  # unreachable branches become NaN rows
        wrist = p - d6 * r[:, :, 2]
        reach = np.arccos(d4 / np.hypot(wrist[:, 0], wrist[:, 1]))
        q1 = _wrap(np.arctan2(wrist[:, 1], wrist[:, 0])[:, None] + math.pi / 2 + _BRANCH * reach[:, None])
        s1, c1 = np.sin(q1), np.cos(q1)
        c5 = (p[:, None, 0] * s1 - p[:, None, 1] * c1 - d4) / d6
        q5 = np.arccos(c5)[:, :, None] * _BRANCH  # (n, 2, 2)
        s5 = np.sin(q5)
        free = np.abs(s5) < 1e-9
        s5 = np.where(free, 1.0, s5)
        x_along = (r[:, None, 0, 0] * s1 - r[:, None, 1, 0] * c1)[:, :, None]
        y_along = (r[:, None, 0, 1] * s1 - r[:, None, 1, 1] * c1)[:, :, None]
        q6 = np.where(free, 0.0, np.arctan2(-y_along / s5, x_along / s5))
        base_1 = _dh_batch(DH_A[0], DH_D[0], DH_ALPHA[0], np.broadcast_to(q1[:, :, None], q5.shape))
        wrist_56 = _dh_batch(DH_A[4], DH_D[4], DH_ALPHA[4], q5) @ _dh_batch(DH_A[5], d6, DH_ALPHA[5], q6)
        link_14 = _invert_batch(base_1) @ flange[:, None, None] @ _invert_batch(wrist_56)  # (n, 2, 2, 4, 4)
        x, y = link_14[..., 0, 3], link_14[..., 1, 3]
        q3 = np.arccos((x * x + y * y - a2 * a2 - a3 * a3) / (2 * a2 * a3))[..., None] * _BRANCH
        q2 = np.arctan2(y, x)[..., None] - np.arctan2(a3 * np.sin(q3), a2 + a3 * np.cos(q3))
        q4 = np.arctan2(link_14[..., 1, 0], link_14[..., 0, 0])[..., None] - q2 - q3
    out = np.empty((len(flange), 2, 2, 2, 6))
    out[..., 0] = q1[:, :, None, None]
    out[..., 1], out[..., 2], out[..., 3] = q2, q3, q4
    out[..., 4], out[..., 5] = q5[..., None], q6[..., None]
    out = _wrap(out).reshape(len(flange), 8, 6)
    out[np.isnan(out).any(axis=2)] = np.nan
    return out


class IKPaths(NamedTuple):
    """Joint paths through poses, one per path (``UR5eKinematics.ik_paths``).

    ``joints[b, k]`` is path b's configuration at pose k, valid for k < ``reached[b]``; ``reached[b]`` is the first
    pose path b has no solution for (the number of poses when it has one everywhere), and ``jumped[b]`` tells why:
    True when a solution exists there but only past ``max_step`` from the one before (a wrist flip).
    """

    joints: np.ndarray  # (b, n, 6)
    reached: np.ndarray  # (b,) int
    jumped: np.ndarray  # (b,) bool


class UR5eKinematics:
    """FK/IK of a UR5e mounted at ``base`` (world pose), for the TCP between the finger pads."""

    def __init__(self, base_position: tuple[float, float, float], base_yaw: float = 0.0) -> None:
        from shared.geometry import quat_from_yaw

        self.world_base = pose_matrix(base_position, quat_from_yaw(base_yaw))
        self.base_world = invert(self.world_base)

    def tcp_matrix(self, q: np.ndarray | list[float]) -> np.ndarray:
        return self.world_base @ fk_flange(q) @ FLANGE_TO_TCP

    def tcp_pose(self, q: np.ndarray | list[float]) -> tuple[np.ndarray, np.ndarray]:
        return matrix_pose(self.tcp_matrix(q))

    def solutions(self, position: np.ndarray, orientation: np.ndarray) -> list[np.ndarray]:
        return list(self._solutions(pose_matrix(position, orientation)))

    def _solutions(self, world_tcp: np.ndarray) -> np.ndarray:
        """All analytic solutions for a TCP pose (4x4 world matrix), as a (k, 6) array."""
        found = ur_analytic_ik.ur5e.inverse_kinematics(self.base_world @ world_tcp @ TCP_TO_FLANGE)
        return np.array(found, dtype=np.float64) if found else np.zeros((0, 6))

    def ik(
        self,
        position: np.ndarray,
        orientation: np.ndarray,
        near: np.ndarray,
        max_step: float | None = None,
    ) -> np.ndarray | None:
        """The IK solution nearest ``near`` (joint-space), within joint limits, or None.

        Each analytic solution is shifted by multiples of 2*pi to the equivalent nearest ``near`` (the solver
        answers in [-pi, pi], the joints turn +-2*pi). With ``max_step`` a solution that needs a larger jump of any
        joint (a wrist flip between consecutive waypoints) is rejected.
        """
        return self.ik_matrix(pose_matrix(position, orientation), near, max_step)

    def ik_matrix(
        self, world_tcp: np.ndarray, near: np.ndarray, max_step: float | None = None
    ) -> np.ndarray | None:
        """``ik`` for a TCP pose given as a 4x4 world matrix (vectorized over the analytic solutions).

        Kept to a dozen array operations: it runs once per waypoint of every validated and executed segment.
        """
        solutions = self._solutions(world_tcp)
        if not len(solutions):
            return None
        # _choose_nearest's choice for one row, written out: this runs hundreds of times per executed segment (the
        # joint-speed check), and the batch function's generality costs 16 us a call (57 -> 73 us measured).
        delta = (solutions - near + math.pi) % _TWO_PI - math.pi  # NaN rows (degenerate solutions) stay NaN
        shifted = near + delta
        # A shift past a limit: the unshifted solution (within +-pi) is always inside the limits.
        beyond = np.abs(shifted) > JOINT_UPPER
        if beyond.any():
            shifted = np.where(beyond, solutions, shifted)
            delta = shifted - near
        step = np.abs(delta)
        cost = step @ _IK_WEIGHTS
        if max_step is not None:
            cost[step.max(axis=1) > max_step] = np.inf
        cost[np.isnan(cost)] = np.inf
        best = int(np.argmin(cost))
        if cost[best] == np.inf:
            return None
        return shifted[best]

    def ik_paths(self, world_tcps: np.ndarray, near: np.ndarray, max_step: float | None = None) -> IKPaths:
        """``ik_matrix`` along many paths at once: each pose's solution nearest the one before it, from ``near``.

        ``world_tcps`` is (b, n, 4, 4): b paths of n TCP poses (pad a shorter path with NaN poses: it ends there).
        ``near`` is (6,) or (b, 6). ``ik_matrix``'s choice pose by pose (``_choose_nearest``: shift by 2*pi toward
        the previous solution, unshifted past a limit, weighted nearest, ``max_step`` per joint), made for every
        path at once on every branch from ``ik_solutions_batch``.
        """
        world_tcps = np.asarray(world_tcps, dtype=np.float64)
        paths, poses = world_tcps.shape[:2]
        flange = self.base_world @ world_tcps.reshape(-1, 4, 4) @ TCP_TO_FLANGE
        solutions = ik_solutions_batch(flange).reshape(paths, poses, 8, 6)
        joints = np.full((paths, poses, 6), np.nan)
        reached = np.full(paths, poses)
        jumped = np.zeros(paths, dtype=bool)
        current = np.broadcast_to(np.asarray(near, dtype=np.float64), (paths, 6)).copy()
        active = np.ones(paths, dtype=bool)
        for k in range(poses):
            chosen, allowed, exists = _choose_nearest(solutions[:, k], current, max_step)
            failed = active & ~allowed
            if failed.any():
                reached[failed] = k
                jumped[failed] = exists[failed]
                active &= allowed
                if not active.any():
                    break
            current = np.where(active[:, None], chosen, current)
            joints[active, k] = current[active]
        return IKPaths(joints, reached, jumped)


def _choose_nearest(
    solutions: np.ndarray, near: np.ndarray, max_step: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``ik_matrix``'s IK choice for b rows at once (``ik_paths``' step): of each row's solutions (b, m, 6; NaN
    rows: degenerate), the one nearest that row's ``near`` (b, 6) by weighted joint travel, each joint shifted by
    2*pi toward it, unshifted past a limit; with ``max_step`` none that moves a joint further. Returns the chosen
    solutions (b, 6), whether a row has one allowed (b,) and whether it has any at all, ``max_step`` aside (b,).
    """
    near = near[:, None]
    delta = (solutions - near + math.pi) % _TWO_PI - math.pi  # NaN rows (degenerate solutions) stay NaN
    shifted = near + delta
    # A shift past a limit: the unshifted solution (within +-pi) is always inside the limits.
    beyond = np.abs(shifted) > JOINT_UPPER
    if beyond.any():
        shifted = np.where(beyond, solutions, shifted)
        delta = np.where(beyond.any(axis=(1, 2))[:, None, None], shifted - near, delta)
    step = np.abs(delta)
    cost = step @ _IK_WEIGHTS
    cost[np.isnan(cost)] = np.inf
    allowed = cost if max_step is None else np.where(step.max(axis=2) > max_step, np.inf, cost)
    rows = np.arange(len(solutions))
    best = np.argmin(allowed, axis=1)
    return shifted[rows, best], allowed[rows, best] < np.inf, (cost < np.inf).any(axis=1)


def _box(
    size: tuple[float, float, float], xyz: tuple[float, float, float], rgba: str, rpy: str = "0 0 0"
) -> str:
    geometry = f'<geometry><box size="{size[0]:.4f} {size[1]:.4f} {size[2]:.4f}"/></geometry>'
    origin = f'<origin xyz="{xyz[0]:.5f} {xyz[1]:.5f} {xyz[2]:.5f}" rpy="{rpy}"/>'
    return (
        f'<visual>{origin}{geometry}<material name="m{rgba.replace(" ", "_")}"><color rgba="{rgba}"/></material></visual>'
        f"<collision>{origin}{geometry}</collision>"
    )


def _cylinder(radius: float, length: float, xyz: tuple[float, float, float], rpy: str, rgba: str) -> str:
    geometry = f'<geometry><cylinder radius="{radius:.4f}" length="{length:.4f}"/></geometry>'
    origin = f'<origin xyz="{xyz[0]:.5f} {xyz[1]:.5f} {xyz[2]:.5f}" rpy="{rpy}"/>'
    return (
        f'<visual>{origin}{geometry}<material name="m{rgba.replace(" ", "_")}"><color rgba="{rgba}"/></material></visual>'
        f"<collision>{origin}{geometry}</collision>"
    )


def _inertial(mass: float) -> str:
    i = max(1e-4, 0.01 * mass)
    return f'<inertial><mass value="{mass}"/><inertia ixx="{i}" iyy="{i}" izz="{i}" ixy="0" ixz="0" iyz="0"/></inertial>'


_BLUE = "0.35 0.55 0.75 1"
_GREY = "0.75 0.77 0.8 1"
_DARK = "0.15 0.15 0.17 1"
_ROT_X = f"{math.pi / 2:.6f} 0 0"  # a cylinder's axis is z; this turns it onto y
_ROT_Y = f"0 {math.pi / 2:.6f} 0"  # ... onto x


def _link_geometry(i: int) -> str:
    """Primitive geometry of link i+1 (its frame: the frame after joint i+1 turned, before the DH offset)."""
    a, d = DH_A[i], DH_D[i]
    if i == 0:  # shoulder: housing around joint 1 up to joint 2
        return _cylinder(0.06, 0.14, (0, 0, 0.09), "0 0 0", _BLUE) + _cylinder(
            0.06, 0.13, (0, 0, d), _ROT_X, _BLUE
        )
    if i == 1:  # upper arm along -x; housing of joint 3 at the far end
        tube = _cylinder(0.05, abs(a) - 0.14, (a / 2, 0, 0.0), _ROT_Y, _GREY)
        return tube + _cylinder(0.055, 0.12, (a, 0, 0), "0 0 0", _BLUE)
    if i == 2:  # forearm along -x, ending short of wrist 1 so the wrist can fold
        return _cylinder(0.038, abs(a) - 0.12, (a / 2 + 0.02, 0, 0.0), _ROT_Y, _GREY)
    # wrists: housing around the joint, offset d along the joint axis
    return _cylinder(0.045, 0.09, (0, 0, d * 0.55), "0 0 0", _BLUE)


@functools.cache
def urdf_text() -> str:
    links = [
        '<link name="base_link">'
        + _inertial(4.0)
        + _cylinder(0.075, 0.09, (0, 0, 0.045), "0 0 0", _DARK)
        + "</link>"
    ]
    joints = []
    parent = "base_link"
    origin = (0.0, 0.0, 0.0, 0.0)  # xyz, roll
    for i in range(6):
        name = f"link_{i + 1}"
        links.append(f'<link name="{name}">{_inertial(LINK_MASS[i])}{_link_geometry(i)}</link>')
        joints.append(
            f'<joint name="{JOINT_NAMES[i]}" type="revolute"><parent link="{parent}"/><child link="{name}"/>'
            f'<origin xyz="{origin[0]:.6f} {origin[1]:.6f} {origin[2]:.6f}" rpy="{origin[3]:.9f} 0 0"/>'
            f'<axis xyz="0 0 1"/><limit lower="{JOINT_LOWER[i]:.6f}" upper="{JOINT_UPPER[i]:.6f}" '
            f'effort="{JOINT_EFFORT[i]}" velocity="{MAX_JOINT_SPEED:.4f}"/></joint>'
        )
        parent = name
        origin = (DH_A[i], 0.0, DH_D[i], DH_ALPHA[i])
    # flange = DH frame 6
    finger_z = PALM_DEPTH + FINGER_LENGTH / 2
    palm = _box((0.05, 0.11, PALM_DEPTH), (0, 0, PALM_DEPTH / 2), _DARK)
    links.append('<link name="flange">' + _inertial(0.6) + palm + "</link>")
    joints.append(
        f'<joint name="flange_joint" type="fixed"><parent link="link_6"/><child link="flange"/>'
        f'<origin xyz="{origin[0]:.6f} {origin[1]:.6f} {origin[2]:.6f}" rpy="{origin[3]:.9f} 0 0"/></joint>'
    )
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = _box(
            (0.022, FINGER_THICKNESS, FINGER_LENGTH), (0, sign * FINGER_THICKNESS / 2, finger_z), _GREY
        )
        links.append(f'<link name="finger_{side}">{_inertial(0.05)}{finger}</link>')
        axis = f"0 {sign:.0f} 0"
        joints.append(
            f'<joint name="finger_{side}_joint" type="prismatic"><parent link="flange"/><child link="finger_{side}"/>'
            f'<origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="{axis}"/>'
            f'<limit lower="0" upper="{MAX_OPENING / 2:.4f}" effort="40" velocity="0.2"/></joint>'
        )
    links.append('<link name="tcp">' + _inertial(0.001) + "</link>")
    joints.append(
        f'<joint name="tcp_joint" type="fixed"><parent link="flange"/><child link="tcp"/>'
        f'<origin xyz="0 0 {TCP_OFFSET}" rpy="0 0 0"/></joint>'
    )
    return '<?xml version="1.0"?>\n<robot name="ur5e">' + "".join(links) + "".join(joints) + "</robot>\n"


@functools.cache
def urdf_path() -> Path:
    """The generated URDF on disk (PyBullet loads files), one per process and content."""
    text = urdf_text()
    directory = Path(tempfile.gettempdir()) / f"antigrounding-{os.getuid()}"
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"ur5e-{abs(hash(text)) % 10**10}.urdf"
    if not path.exists() or path.read_text() != text:
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(text)
        tmp.replace(path)
    return path
