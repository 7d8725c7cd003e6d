"""Timing a validated segment for the robot, and checking the timing against the configured limits.

A validated segment is geometry only: waypoints and their (SLERPed) orientations. The executor gives it a time law
at the control period (8 ms at 125 Hz) and commands one sample per period. Every sample lies exactly on the
validated path: on the straight line between two consecutive waypoints, with the SLERP of their orientations at the
same fraction, so the commanded path is the validated polyline itself and passes through every waypoint's pose
(the run ends, where the path turns, are samples themselves).

The time law: the path is cut into straight runs (where the direction, or the ratio of rotation to translation,
changes); each run is travelled rest to rest on a trapezoidal profile of its path parameter, limited by
``max_tool_speed``, ``max_tool_angular_speed`` and ``max_tool_acceleration``. ``check`` then measures what would be
commanded (finite differences over the samples, at rest before and after) and refuses the segment with a
``SafetyError`` naming the limit it would break; ``plan_within_limits`` also follows the samples through the
UR5e's analytic IK and slows the time law down where the joints would exceed ``max_joint_speed``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from shared.errors import SafetyError
from shared.geometry import normalize, quat_conjugate, quat_multiply
from shared.sim.ur5e import UR5eKinematics

_SAME = 1e-6  # relative tolerance for "the same direction / the same rotation ratio"
_TOLERANCE = 1e-6  # measured values may exceed a limit by this fraction (float rounding), no more


@dataclass(frozen=True)
class MotionLimits:
    tool_speed: float  # m/s
    tool_acceleration: float  # m/s^2
    tool_angular_speed: float  # rad/s
    joint_speed: float  # rad/s


@dataclass
class Trajectory:
    """One sample per control period; ``progress[k]`` is sample k's position along the waypoints (index + fraction)."""

    dt: float
    positions: np.ndarray  # (k, 3)
    orientations: np.ndarray  # (k, 4)
    progress: np.ndarray  # (k,)

    def __len__(self) -> int:
        return len(self.positions)

    @property
    def duration(self) -> float:
        return (len(self.positions) - 1) * self.dt


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Rotation angle between two orientations, accurate for tiny angles too (acos is not: ~1e-8 rad of noise)."""
    r = quat_multiply(quat_conjugate(normalize(a)), normalize(b))
    return 2.0 * math.atan2(float(np.linalg.norm(r[:3])), abs(float(r[3])))


def slerp_exact(a: np.ndarray, b: np.ndarray, f: float) -> np.ndarray:
    """SLERP at constant angular rate for any angle (``shared.geometry.slerp`` normalises a lerp for close
    orientations, which is what the twin's waypoints are; between two of them the exact rate keeps the angular
    speed of the samples exactly what the time law says)."""
    a, b = normalize(a), normalize(b)
    r = quat_multiply(quat_conjugate(a), b)
    if r[3] < 0:
        r = -r
    s = float(np.linalg.norm(r[:3]))
    if s < 1e-15:
        return a
    angle = 2.0 * math.atan2(s, float(r[3]))
    half = 0.5 * f * angle
    step = np.concatenate([r[:3] / s * math.sin(half), [math.cos(half)]])
    return quat_multiply(a, step)


def _runs(
    lengths: np.ndarray, angles: np.ndarray, directions: np.ndarray, costs: np.ndarray
) -> list[list[int]]:
    """Group consecutive moving intervals that share a direction and a rotation-to-translation ratio."""
    runs: list[list[int]] = []
    key: tuple[np.ndarray | None, float, float] | None = None
    for i in np.nonzero(costs > 0)[0]:
        direction = directions[i] if lengths[i] > 1e-12 else None
        ratio_lin, ratio_ang = lengths[i] / costs[i], angles[i] / costs[i]
        if key is not None and runs:
            last_dir, last_lin, last_ang = key
            same_dir = (direction is None and last_dir is None) or (
                direction is not None
                and last_dir is not None
                and float(np.linalg.norm(direction - last_dir)) < _SAME
            )
            same_ratio = abs(ratio_lin - last_lin) <= _SAME * max(last_lin, 1e-12) and abs(
                ratio_ang - last_ang
            ) <= _SAME * max(last_ang, 1e-12)
            if same_dir and same_ratio and runs[-1][-1] == i - 1:
                runs[-1].append(int(i))
                continue
        runs.append([int(i)])
        key = (direction, ratio_lin, ratio_ang)
    return runs


def _profile(total: float, acceleration: float, dt: float) -> np.ndarray:
    """Samples of a rest-to-rest trapezoid over ``total`` (rate limit 1) at t = dt, 2 dt, ..., ending exactly at it."""
    if total <= 0:
        return np.zeros(0)
    if total >= 1.0 / acceleration:  # reaches the rate limit
        t_acc = 1.0 / acceleration
        duration = total + t_acc
    else:
        t_acc = math.sqrt(total / acceleration)
        duration = 2 * t_acc
    peak = acceleration * t_acc
    count = max(1, math.ceil(duration / dt - 1e-9))
    t = np.minimum(np.arange(1, count + 1) * dt, duration)
    u = np.where(
        t < t_acc,
        0.5 * acceleration * t**2,
        np.where(
            t <= duration - t_acc,
            0.5 * acceleration * t_acc**2 + peak * (t - t_acc),
            total - 0.5 * acceleration * (duration - t) ** 2,
        ),
    )
    u[-1] = total
    return np.minimum(u, total)


def plan(waypoints: np.ndarray, orientations: np.ndarray, limits: MotionLimits, dt: float) -> Trajectory:
    """Time the validated path: samples every ``dt`` along it, within the speed and acceleration limits."""
    waypoints = np.asarray(waypoints, dtype=np.float64)
    orientations = np.asarray(orientations, dtype=np.float64)
    deltas = np.diff(waypoints, axis=0)
    lengths = np.linalg.norm(deltas, axis=1)
    angles = np.array([angle_between(a, b) for a, b in itertools.pairwise(orientations)])
    directions = deltas / np.maximum(lengths, 1e-300)[:, None]
    # The time each interval needs at the limits: the path parameter u is "seconds at full speed".
    costs = np.maximum(lengths / limits.tool_speed, angles / limits.tool_angular_speed)
    costs[(lengths < 1e-12) & (angles < 1e-12)] = 0.0
    positions = [waypoints[0]]
    quats = [orientations[0]]
    progress = [0.0]
    for run in _runs(lengths, angles, directions, costs):
        # Acceleration of u such that neither the linear nor the angular acceleration exceeds its limit (the
        # angular one is the linear limit scaled by the two speed limits' ratio).
        linear_rate = max(lengths[i] / costs[i] for i in run)
        angular_rate = max(angles[i] / costs[i] for i in run)
        bounds = []
        if linear_rate > 0:
            bounds.append(limits.tool_acceleration / linear_rate)
        if angular_rate > 0:
            bounds.append(
                limits.tool_acceleration * limits.tool_angular_speed / limits.tool_speed / angular_rate
            )
        acceleration = min(bounds)
        edges = np.concatenate([[0.0], np.cumsum(costs[run])])
        for u in _profile(float(edges[-1]), acceleration, dt):
            j = min(int(np.searchsorted(edges, u, side="right")) - 1, len(run) - 1)
            i = run[j]
            f = 1.0 if costs[i] == 0 else min(1.0, max(0.0, (u - edges[j]) / costs[i]))
            if j == len(run) - 1 and u >= edges[-1]:
                f = 1.0
            positions.append(waypoints[i] + f * deltas[i] if f < 1.0 else waypoints[i + 1])
            quats.append(
                slerp_exact(orientations[i], orientations[i + 1], f) if f < 1.0 else orientations[i + 1]
            )
            progress.append(i + f)
    if len(positions) == 1:  # nothing moves: the one pose is the last waypoint's
        positions, quats, progress = [waypoints[-1]], [orientations[-1]], [float(len(waypoints) - 1)]
    else:
        # Orientation-only tails (equal positions, equal orientations) end on the last waypoint exactly.
        positions[-1], quats[-1] = waypoints[-1], orientations[-1]
        progress[-1] = float(len(waypoints) - 1)
    return Trajectory(
        dt=dt, positions=np.array(positions), orientations=np.array(quats), progress=np.array(progress)
    )


def measured(trajectory: Trajectory) -> dict[str, float]:
    """Peak tool speed, acceleration and angular speed of the samples, starting and ending at rest."""
    x = trajectory.positions
    dt = trajectory.dt
    padded = np.concatenate([x[:1], x, x[-1:]])
    velocity = np.diff(padded, axis=0) / dt
    acceleration = np.diff(velocity, axis=0) / dt
    angles = [
        angle_between(a, b)
        for a, b in zip(trajectory.orientations[:-1], trajectory.orientations[1:], strict=True)
    ]
    return {
        "max_tool_speed": float(np.linalg.norm(velocity, axis=1).max()) if len(velocity) else 0.0,
        "max_tool_acceleration": float(np.linalg.norm(acceleration, axis=1).max())
        if len(acceleration)
        else 0.0,
        "max_tool_angular_speed": float(max(angles) / dt) if angles else 0.0,
    }


def check(trajectory: Trajectory, limits: MotionLimits) -> dict[str, float]:
    """Refuse a trajectory that would exceed a tool limit; return what was measured."""
    peaks = measured(trajectory)
    for key, limit, unit in (
        ("max_tool_speed", limits.tool_speed, "m/s"),
        ("max_tool_acceleration", limits.tool_acceleration, "m/s^2"),
        ("max_tool_angular_speed", limits.tool_angular_speed, "rad/s"),
    ):
        if peaks[key] > limit * (1 + _TOLERANCE) + 1e-12:
            raise SafetyError(
                f"the segment would need {peaks[key]:.3f} {unit}, over executor.{key} = {limit} {unit}"
            )
    return peaks


def joint_speed(
    trajectory: Trajectory, kin: UR5eKinematics, start: np.ndarray, max_joint_step: float = 0.5
) -> float:
    """Follow the samples with the analytic IK from ``start``; the peak joint speed, rad/s.

    Pose by pose with the library's IK, not the batch (``UR5eKinematics.ik_paths``): the peak sets how much a
    segment is slowed, the simulated world's physics is chaotic, and the batch's solutions differ in the 12th digit
    (with it, 5 of 80 seeded study episodes took other steps, all in tasks that turn the tool).
    """
    q = np.asarray(start, dtype=np.float64)
    peak = 0.0
    for k, (p, o) in enumerate(zip(trajectory.positions, trajectory.orientations, strict=True)):
        solution = kin.ik(p, o, q, max_joint_step)
        if solution is None:
            raise SafetyError(f"sample {k} of the segment has no IK solution near the current joints")
        if k:
            peak = max(peak, float(np.abs(solution - q).max()) / trajectory.dt)
        q = solution
    return peak


def plan_within_limits(
    waypoints: np.ndarray,
    orientations: np.ndarray,
    limits: MotionLimits,
    dt: float,
    kin: UR5eKinematics | None = None,
    joints: np.ndarray | None = None,
    attempts: int = 4,
) -> tuple[Trajectory, dict[str, float]]:
    """``plan`` + ``check``, slowing the tool down where the joints would exceed ``limits.joint_speed``.

    Near a singularity a modest tool speed can need fast joints; the tool limits are scaled down until the joints
    fit. A segment whose joints cannot fit (or that has no IK solution along it) is refused.
    """
    scaled = limits
    peak = 0.0
    for _ in range(attempts):
        trajectory = plan(waypoints, orientations, scaled, dt)
        peaks = check(trajectory, limits)
        if kin is None or joints is None:
            return trajectory, peaks
        peak = joint_speed(trajectory, kin, joints)
        peaks["max_joint_speed"] = peak
        if peak <= limits.joint_speed * (1 + _TOLERANCE):
            return trajectory, peaks
        # Speeds by f and the acceleration by f² stretch the whole timing by 1/f, so every joint speed scales by f
        # (an acceleration scaled by f alone leaves a short, accelerating segment's speeds at only √f).
        factor = 0.98 * limits.joint_speed / peak
        scaled = MotionLimits(
            tool_speed=scaled.tool_speed * factor,
            tool_acceleration=scaled.tool_acceleration * factor**2,
            tool_angular_speed=scaled.tool_angular_speed * factor,
            joint_speed=limits.joint_speed,
        )
    raise SafetyError(
        f"the segment would need a joint speed of {peak:.3f} rad/s even slowed down, over "
        f"executor.max_joint_speed = {limits.joint_speed} rad/s"
    )
