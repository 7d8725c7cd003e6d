"""The executor's time law and frames: samples on the validated path, limits that hold and that refuse, UR poses.

No robot here: ``services.executor.motion`` and ``services.executor.frames`` against hand-made segments and the
UR5e's DH kinematics (the same kinematics the fake controller uses on its side).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.cli import fake_ur
from services.executor import motion
from services.executor.frames import BaseFrame, continuous_rotvec
from shared import tasks
from shared.errors import SafetyError
from shared.geometry import (
    interpolate_segment,
    quat_angle,
    quat_from_axis_angle,
    quat_multiply,
    quat_to_rotvec,
    rotvec_to_quat,
    slerp,
)
from shared.sim import cell, ur5e

LIMITS = motion.MotionLimits(tool_speed=0.25, tool_acceleration=1.0, tool_angular_speed=1.0, joint_speed=1.0)
DOWN = np.array(cell.TOOL_DOWN)


def on_path(point: np.ndarray, orientation: np.ndarray, waypoints: np.ndarray, orientations: np.ndarray):
    """Distance of a sample from the polyline, and its orientation error from the SLERP at the same fraction."""
    best = (math.inf, math.inf, -1.0)
    for i in range(len(waypoints) - 1):
        a, b = waypoints[i], waypoints[i + 1]
        span = b - a
        length2 = float(span @ span)
        f = 0.0 if length2 == 0 else min(1.0, max(0.0, float((point - a) @ span) / length2))
        distance = float(np.linalg.norm(a + f * span - point))
        if distance < best[0] - 1e-12:
            best = (distance, quat_angle(orientation, slerp(orientations[i], orientations[i + 1], f)), i + f)
    return best


def turned(angle: float) -> np.ndarray:
    """The tool pointing down, turned by ``angle`` about world z."""
    return quat_multiply(quat_from_axis_angle((0, 0, 1), angle), DOWN)


def twin_like_segment(offset, turn: float = 0.0):
    """What the twin validates: straight, 1 cm spacing, SLERP to an end orientation when there is one."""
    start = np.array([0.05, 0.0, 0.95])
    return interpolate_segment(start, start + np.array(offset), 0.01, DOWN, turned(turn) if turn else None)


@pytest.mark.parametrize(
    ("offset", "turn"),
    [
        pytest.param((0.12, 0.0, -0.08), 0.0, id="straight"),
        pytest.param((0.0, 0.1, 0.0), 0.8, id="straight-with-slerp"),
        pytest.param((0.004, 0.0, 0.0), 0.0, id="shorter-than-the-acceleration-ramp"),
    ],
)
def test_every_sample_lies_on_the_validated_path_with_its_slerp_orientation(offset, turn):
    waypoints, orientations = twin_like_segment(offset, turn)
    trajectory = motion.plan(waypoints, orientations, LIMITS, 1 / 125)
    assert np.array_equal(trajectory.positions[0], waypoints[0])
    assert np.array_equal(trajectory.positions[-1], waypoints[-1])
    assert np.array_equal(trajectory.orientations[-1], orientations[-1])
    fractions = []
    for p, q in zip(trajectory.positions, trajectory.orientations, strict=True):
        distance, turn_error, fraction = on_path(p, q, waypoints, orientations)
        assert distance < 1e-12 and turn_error < 1e-7
        fractions.append(fraction)
    assert np.all(np.diff(fractions) >= -1e-12)  # forward only, through every waypoint in order
    np.testing.assert_allclose(fractions, trajectory.progress, atol=1e-9)
    peaks = motion.check(trajectory, LIMITS)
    assert peaks["max_tool_speed"] <= LIMITS.tool_speed * (1 + 1e-6)
    assert peaks["max_tool_acceleration"] <= LIMITS.tool_acceleration * (1 + 1e-6)
    assert peaks["max_tool_angular_speed"] <= LIMITS.tool_angular_speed * (1 + 1e-6)


def test_a_long_segment_cruises_at_the_speed_limit_and_its_duration_follows():
    waypoints, orientations = twin_like_segment((0.3, 0.0, 0.0))
    trajectory = motion.plan(waypoints, orientations, LIMITS, 1 / 125)
    peaks = motion.measured(trajectory)
    assert peaks["max_tool_speed"] == pytest.approx(0.25, rel=1e-6)
    # 0.3 m at 0.25 m/s plus one ramp time (v/a = 0.25 s) for accelerating and braking
    assert trajectory.duration == pytest.approx(0.3 / 0.25 + 0.25, abs=1 / 125)


def test_a_corner_is_a_sample_and_the_arm_rests_there():
    waypoints = np.array([[0.0, 0.0, 1.0], [0.05, 0.0, 1.0], [0.05, 0.05, 1.0]])
    orientations = np.tile(DOWN, (3, 1))
    trajectory = motion.plan(waypoints, orientations, LIMITS, 1 / 125)
    corner = [k for k, p in enumerate(trajectory.positions) if np.array_equal(p, waypoints[1])]
    assert len(corner) == 1
    k = corner[0]
    # At rest on the corner: the step into it and the step out of it are both tiny.
    assert np.linalg.norm(trajectory.positions[k] - trajectory.positions[k - 1]) < 1e-4
    assert np.linalg.norm(trajectory.positions[k + 1] - trajectory.positions[k]) < 1e-4
    motion.check(trajectory, LIMITS)


def test_a_pure_rotation_is_timed_by_the_angular_speed_limit():
    waypoints = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    orientations = np.array([DOWN, turned(1.0)])
    trajectory = motion.plan(waypoints, orientations, LIMITS, 1 / 125)
    assert motion.measured(trajectory)["max_tool_angular_speed"] == pytest.approx(1.0, rel=1e-3)
    assert quat_angle(trajectory.orientations[-1], orientations[-1]) < 1e-7


@pytest.mark.parametrize(
    ("field", "tighter"),
    [
        pytest.param("tool_speed", motion.MotionLimits(0.1, 1.0, 1.0, 1.0), id="speed"),
        pytest.param("tool_acceleration", motion.MotionLimits(0.25, 0.5, 1.0, 1.0), id="acceleration"),
        pytest.param("tool_angular_speed", motion.MotionLimits(0.25, 1.0, 0.2, 1.0), id="angular-speed"),
    ],
)
def test_a_timing_over_a_limit_is_refused_naming_the_limit(field, tighter):
    waypoints, orientations = twin_like_segment((0.2, 0.0, 0.0), 0.8)
    fast = motion.plan(waypoints, orientations, LIMITS, 1 / 125)
    with pytest.raises(SafetyError) as caught:
        motion.check(fast, tighter)
    assert f"executor.max_{field}" in caught.value.message


def test_joint_speeds_slow_the_tool_down_and_a_path_without_ik_is_refused():
    kin = ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
    scene = tasks.load_task("sponge_stacking").reset(0)
    q0 = np.array(scene.robot_joints)
    start, orientation = kin.tcp_pose(q0)
    waypoints, orientations = interpolate_segment(
        start, start + np.array([0.15, 0.0, 0.0]), 0.01, orientation, None
    )
    free = motion.plan(waypoints, orientations, LIMITS, 1 / 125)
    strict = motion.MotionLimits(0.25, 1.0, 1.0, joint_speed=0.2)
    assert motion.joint_speed(free, kin, q0) > strict.joint_speed
    slowed, peaks = motion.plan_within_limits(waypoints, orientations, strict, 1 / 125, kin, q0)
    assert peaks["max_joint_speed"] <= strict.joint_speed * (1 + 1e-6)
    assert slowed.duration > free.duration
    assert np.array_equal(slowed.positions[-1], waypoints[-1])
    # A short segment never leaves its acceleration phase: one rescale must still bring its joints within limits.
    short, short_orientations = interpolate_segment(
        start, start + np.array([0.0, 0.0, 0.03]), 0.01, orientation, None
    )
    quick = motion.joint_speed(motion.plan(short, short_orientations, LIMITS, 1 / 125), kin, q0)
    tenth = motion.MotionLimits(0.25, 1.0, 1.0, joint_speed=quick / 10)
    _, peaks = motion.plan_within_limits(short, short_orientations, tenth, 1 / 125, kin, q0, attempts=2)
    assert peaks["max_joint_speed"] <= tenth.joint_speed * (1 + 1e-6)
    far = np.array([start, start + np.array([0.0, 0.0, 2.0])])  # 2 m up: out of reach
    with pytest.raises(SafetyError, match="no IK solution"):
        motion.plan_within_limits(far, np.tile(orientation, (2, 1)), LIMITS, 1 / 125, kin, q0)


def test_ur_poses_round_trip_and_agree_with_the_controllers_own_forward_kinematics():
    frame = BaseFrame(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
    kin = ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
    rng = np.random.default_rng(7)
    for _ in range(20):
        q = rng.uniform(-2.5, 2.5, 6)
        position, orientation = kin.tcp_pose(q)
        pose = frame.to_ur(position, orientation)
        # The controller (the fake's independent DH code and rotation vectors) reports this pose for q.
        tcp = np.eye(4)
        tcp[2, 3] = ur5e.TCP_OFFSET
        reported = fake_ur.matrix_to_pose(fake_ur.fk_flange(q) @ tcp)
        np.testing.assert_allclose(pose[:3], reported[:3], atol=1e-12)
        assert quat_angle(rotvec_to_quat(pose[3:]), rotvec_to_quat(reported[3:])) < 1e-7
        back_position, back_orientation = frame.to_world(pose)
        np.testing.assert_allclose(back_position, position, atol=1e-12)
        assert quat_angle(back_orientation, orientation) < 1e-7


def test_rotation_vectors_stay_continuous_through_180_degrees():
    axis = np.array([1.0, 0.0, 0.0])
    angles = np.linspace(math.pi - 0.02, math.pi + 0.02, 9)  # crosses the half turn
    previous = None
    path = []
    for angle in angles:
        r = continuous_rotvec(quat_to_rotvec(quat_from_axis_angle(axis, angle)), previous)
        path.append(r)
        previous = r
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps.max() < 0.01  # no flip of the whole vector
    for r, angle in zip(path, angles, strict=True):
        assert quat_angle(rotvec_to_quat(r), quat_from_axis_angle(axis, angle)) < 1e-7
