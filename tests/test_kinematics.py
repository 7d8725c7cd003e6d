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


def _same_angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs((a - b + np.pi) % (2 * np.pi) - np.pi).max(axis=-1)


def test_the_batched_closed_form_gives_ur_analytic_iks_solution_sets():
    """Every solution the library finds is among the batch's, each batch solution reaches the pose, and a pose out
    of reach has none (NaN rows)."""
    rng = np.random.default_rng(11)
    qs = rng.uniform(-np.pi, np.pi, (400, 6))
    flanges = np.stack([ur5e.fk_flange(q) for q in qs] + [ur5e.fk_flange(qs[0])])
    flanges[-1][:3, 3] = (1.5, 1.5, 0.5)  # beyond the arm's 0.85 m reach
    solved = ur5e.ik_solutions_batch(flanges)
    assert solved.shape == (401, 8, 6)
    for k, q in enumerate(qs):
        found = solved[k][~np.isnan(solved[k]).any(axis=1)]
        assert _same_angles(found, q).min() < 1e-8  # the configuration the pose came from is one of them
        library = ur_analytic_ik.ur5e.inverse_kinematics(np.ascontiguousarray(flanges[k]))
        assert len(found) == len(library)
        for solution in library:
            assert _same_angles(found, solution).min() < 1e-8
        for solution in found:
            np.testing.assert_allclose(ur5e.fk_flange(solution), flanges[k], atol=1e-9)
        assert np.all(np.abs(found) <= np.pi + 1e-12)
    assert np.isnan(solved[-1]).all()


def test_ik_paths_choose_what_ik_matrix_chooses_pose_by_pose_and_stop_where_it_fails():
    """Paths through the workspace, one with a wrist flip and one leaving the reach: the batch picks the solution
    ``ik_matrix`` picks from the same previous one, and ends each path where ``ik_matrix`` first returns None."""
    kin = ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
    home = np.array(cell.HOME_REFERENCE)
    rng = np.random.default_rng(5)
    paths = []
    for _ in range(6):
        q = home + rng.uniform(-0.4, 0.4, 6)
        ends = [kin.tcp_matrix(q + t * rng.uniform(-0.6, 0.6, 6)) for t in np.linspace(0, 1, 12)]
        paths.append(np.stack(ends))
    flipped = home.copy()
    flipped[4] += 1.0
    jump = np.stack([kin.tcp_matrix(home)] * 3 + [kin.tcp_matrix(flipped)] * 9)
    away = np.stack([kin.tcp_matrix(home)] * 12)
    away[5:, :3, 3] = (2.0, 2.0, 0.7)
    paths += [jump, away]
    batch = kin.ik_paths(np.stack(paths), home, max_step=0.5)
    for b, poses in enumerate(paths):
        q, reached, jumped = home, len(poses), False
        for k, pose in enumerate(poses):
            solution = kin.ik_matrix(pose, q, 0.5)
            if solution is None:
                reached, jumped = k, kin.ik_matrix(pose, q) is not None
                break
            np.testing.assert_allclose(batch.joints[b, k], solution, atol=1e-9)
            q = solution
        assert (batch.reached[b], batch.jumped[b]) == (reached, jumped)
    assert (batch.reached[-2], batch.jumped[-2]) == (3, True)  # the wrist flip
    assert (batch.reached[-1], batch.jumped[-1]) == (5, False)  # out of reach
