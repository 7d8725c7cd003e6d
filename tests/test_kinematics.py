"""The UR5e model: DH forward kinematics, the generated URDF in PyBullet and the analytic IK agree."""

from __future__ import annotations

import numpy as np
import pytest
import ur_analytic_ik

from shared.geometry import quat_angle
from shared.sim import cell, ur5e
from shared.sim.world import World
from shared.tasks import load_task

RNG = np.random.default_rng(7)
RANDOM_Q = [RNG.uniform(-np.pi, np.pi, 6) for _ in range(25)]


@pytest.fixture(scope="module")
def world():
    w = World(load_task("sponge_stacking").reset(0))
    yield w
    w.close()


@pytest.mark.parametrize("q", RANDOM_Q[:10])
def test_dh_fk_matches_the_published_table_via_ur_analytic_ik(q):
    np.testing.assert_allclose(ur5e.fk_flange(q), ur_analytic_ik.ur5e.forward_kinematics(*q), atol=1e-9)


def test_urdf_link_frames_match_dh_fk_to_a_micrometre(world):
    for q in RANDOM_Q:
        world.set_joints(q)
        expected = world.kin.tcp_matrix(q)[:3, 3]
        actual, _ = world.link_pose(world.tcp_link)
        assert np.linalg.norm(actual - expected) < 1e-6


def test_ik_round_trip_returns_the_nearest_solution():
    kin = ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
    home = np.array(cell.HOME_REFERENCE)
    for _ in range(20):
        q = home + RNG.uniform(-0.3, 0.3, 6)
        position, orientation = kin.tcp_pose(q)
        solution = kin.ik(position, orientation, q)
        assert solution is not None
        np.testing.assert_allclose(solution, q, atol=1e-6)
        back_position, back_orientation = kin.tcp_pose(solution)
        assert np.linalg.norm(back_position - position) < 1e-9
        assert quat_angle(back_orientation, orientation) < 1e-6


def test_ik_rejects_a_large_joint_jump_between_waypoints():
    kin = ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
    q = np.array(cell.HOME_REFERENCE)
    flipped = q.copy()
    flipped[4] += 1.0  # the same arm, the wrist turned a radian
    position, orientation = kin.tcp_pose(flipped)
    assert kin.ik(position, orientation, q, max_step=0.5) is None
    solution = kin.ik(position, orientation, q)
    assert solution is not None and np.abs(solution - flipped).max() < 1e-6


def test_unreachable_pose_has_no_solution():
    kin = ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
    assert kin.ik(np.array([2.0, 2.0, 0.7]), np.array(cell.TOOL_DOWN), np.array(cell.HOME_REFERENCE)) is None
