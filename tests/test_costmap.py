"""The oracle's cost to go (privileged: true shapes and poses): around a maze wall the carried turtle cannot be
lifted over, up and out of a drawer before across to the mat, and the plain straight funnel distance where nothing
is in the way. Scenes and states come from the real twin driven by the tasks' reference solutions."""

from __future__ import annotations

import numpy as np
import pytest

from services.cli.reference import ReferenceSolver
from services.evaluator.costmap import convex_hull, gripper_prisms, scene_cost
from services.evaluator.oracle import Oracle, approach_potential, stage_progress
from services.twin.twin import DigitalTwin
from shared.cameras import load_views
from shared.geometry import quat_to_matrix
from shared.messages import Segment
from shared.settings.evaluator import OracleEvaluatorConfig
from shared.sim.shapes import primitive_distances, primitive_inside
from tests.conftest import twin_after


def _segment(twin: DigitalTwin, cid: int, target: np.ndarray) -> Segment:
    here = np.array(twin.snapshot().tcp.position)
    waypoints = np.linspace(here, target, 8)
    return Segment(id=cid, waypoints=waypoints, orientations=np.tile(twin.snapshot().tcp.orientation, (8, 1)))


@pytest.fixture(scope="module")
def maze():
    twin = twin_after("maze_navigation", 3, 1)  # the turtle is held at its start cell
    yield twin
    twin.close()


def test_the_cost_to_go_ranks_a_detour_above_a_wall_blocked_straight_move(maze):
    state = maze.snapshot()
    assert state.attached == "turtle"
    goal = maze.stage_goal(1)
    progress = stage_progress(maze.task, 1, maze.scene, state, goal)
    here = np.array(state.tcp.position)
    exit_ = goal.final_tcp
    toward = (exit_ - here) * [1, 1, 0]
    straight = here + 0.06 * toward / np.linalg.norm(
        toward
    )  # toward the exit, into the wall below the start row
    detour = here + np.array([0.06, 0.0, 0.0])  # along the start corridor, where the route goes first
    # The straight move ends nearer the exit as the crow flies, yet the walls make it the worse one.
    assert np.linalg.norm(straight - exit_) < np.linalg.norm(detour - exit_)
    assert progress(detour) < progress(here) < progress(straight)
    # The oracle's task alignment says the same: the detour advances the stage, the straight move does not.
    o = Oracle(OracleEvaluatorConfig(name="o", provider="oracle"), load_views(), 320, 240)
    truth, _ = o.true_scores(
        maze.task, maze.scene, state, 1, [_segment(maze, 1, straight), _segment(maze, 2, detour)]
    )
    assert truth[2][1] > 4.0 > truth[1][1]  # alignment: 4 is no progress


def test_the_straight_funnel_would_rank_them_the_other_way(maze):
    """What the cost to go fixes: the obstacle-blind distance prefers the wall."""
    state = maze.snapshot()
    goal = maze.stage_goal(1)
    blind = stage_progress(maze.task, 1, maze.scene, state, goal, around_obstacles=False)
    here = np.array(state.tcp.position)
    toward = (goal.final_tcp - here) * [1, 1, 0]
    straight = here + 0.06 * toward / np.linalg.norm(toward)
    detour = here + np.array([0.06, 0.0, 0.0])
    assert blind(straight) < blind(detour)


def test_the_cost_to_go_lifts_the_screwdriver_out_of_the_drawer_before_crossing():
    twin = twin_after("drawer_retrieval", 1, 3)  # drawer open, screwdriver held inside it
    try:
        state = twin.snapshot()
        assert state.attached == "screwdriver"
        goal = twin.stage_goal(3)
        progress = stage_progress(twin.task, 3, twin.scene, state, goal)
        here = np.array(state.tcp.position)
        toward = (goal.final_tcp - here) * [1, 1, 0]
        toward /= np.linalg.norm(toward)
        up = here + np.array([0.0, 0.0, 0.04])
        # 4 cm up beats 4 cm toward the mat: that puts the screwdriver into the drawer's front wall, from where
        # no free path leads on.
        assert progress(up) < progress(here) < progress(here + 0.04 * toward)
        # Over the walls the way to the mat is as long as the obstacle-blind funnel says.
        blind = stage_progress(twin.task, 3, twin.scene, state, goal, around_obstacles=False)
        high = here + np.array([0.0, 0.0, 0.15])
        assert progress(high) == pytest.approx(blind(high), abs=0.01)
    finally:
        twin.close()


def test_inside_the_drop_band_only_the_horizontal_offset_is_left_to_go():
    """A placement works from a band of heights (the body drops onto its support): a precise candidate higher up in
    the band beats a sloppier one lower down."""
    twin = twin_after("sponge_stacking", 0, 1)  # the yellow sponge is held
    try:
        state = twin.snapshot()
        goal = twin.stage_goal(1)
        progress = stage_progress(twin.task, 1, twin.scene, state, goal)
        precise_high = goal.final_tcp + np.array([0.002, 0.0, 0.02])
        sloppy_low = goal.final_tcp + np.array([0.008, 0.0, 0.002])
        assert progress(precise_high) < progress(sloppy_low)
    finally:
        twin.close()


def test_with_nothing_in_the_way_the_cost_is_the_straight_funnel_distance():
    twin = twin_after("sponge_stacking", 0, 0)
    try:
        state = twin.snapshot()
        goal = twin.stage_goal(0)
        progress = stage_progress(twin.task, 0, twin.scene, state, goal)
        here = np.array(state.tcp.position)
        for offset in ([0.05, 0.0, 0.0], [0.0, -0.05, -0.03], [-0.04, 0.04, -0.1]):
            point = here + np.array(offset)
            assert progress(point) == pytest.approx(
                approach_potential(point, goal.final_tcp, goal.approach_height), rel=1e-6
            )
    finally:
        twin.close()


def test_a_grasp_is_approached_from_above_the_gap_between_the_fingers():
    """The pads must come down beside the object: low beside the sponge across the jaw is worse than above it."""
    twin = twin_after("sponge_stacking", 0, 0)
    try:
        goal = twin.stage_goal(0)
        # Turn the jaw to the grasp orientation first, as the stage's segments do.
        ReferenceSolver(twin).move(0, goal.tcp_position + np.array([0.0, 0.0, 0.1]))
        state = twin.snapshot()
        goal = twin.stage_goal(0)
        progress = stage_progress(twin.task, 0, twin.scene, state, goal)
        across = quat_to_matrix(state.tcp.orientation)[:, 1] * [1, 1, 0]  # the jaw closes along the TCP's y
        across /= np.linalg.norm(across)
        above = goal.tcp_position + np.array([0.0, 0.0, 0.04])
        pad_on_top = goal.tcp_position + 0.025 * across + np.array([0.0, 0.0, 0.02])
        assert np.linalg.norm(pad_on_top - goal.tcp_position) < np.linalg.norm(above - goal.tcp_position)
        assert progress(above) < progress(pad_on_top)
    finally:
        twin.close()


def test_a_stage_that_turns_the_held_body_measures_the_way_through_a_gap_only_the_turned_body_fits(maze):
    # The turtle is held across the corridor it starts in; the maze's exit (70 mm) takes it only turned along the
    # maze's rows (45 mm across, 94 mm along with the pads). The stage turns it (an align relation), so the cost to
    # go runs through the exit; for the tool as it points now there is no way out at all.
    state = maze.snapshot()
    goal = maze.stage_goal(1)
    task, scene = maze.task, maze.scene
    here = np.array(state.tcp.position)
    lifted = float(state.body("turtle").position[2]) - goal.rest_height
    ceiling = float(here[2]) + goal.max_lift - lifted  # kept low: not over the walls
    turned = scene_cost(scene, state, goal.final_tcp, "turtle", ceiling, turnable=True)
    as_held = scene_cost(scene, state, goal.final_tcp, "turtle", ceiling)
    assert turned.cost(here) < 1.0 < as_held.cost(here)  # UNREACHABLE adds a metre where no free path exists
    assert task.stages[1].relation == "align"
    assert stage_progress(task, 1, scene, state, goal)(here) == pytest.approx(
        turned.cost(here), rel=0.05, abs=0.02
    )


def _reference_hull(points: np.ndarray) -> np.ndarray:
    """The textbook monotone chain, with its turn as a function: what ``convex_hull`` must give point for point."""
    pts = sorted({(round(float(x), 9), round(float(y), 9)) for x, y in points})
    if len(pts) < 3:
        return np.array(pts)

    def turn(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for p in pts:
        while len(lower) >= 2 and turn(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and turn(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def test_the_hull_is_the_monotone_chain_point_for_point():
    rng = np.random.default_rng(3)
    cases = [rng.normal(size=(n, 2)) for n in (1, 2, 3, 5, 8, 30) for _ in range(40)]
    cases += [np.round(rng.normal(size=(12, 2)), 1) for _ in range(40)]  # repeated and collinear points
    cases.append(np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [1.0, 1.0]]))
    for points in cases:
        np.testing.assert_array_equal(convex_hull(points), _reference_hull(points))


def test_the_pads_alone_are_the_first_two_of_the_gripper_prisms():
    rng = np.random.default_rng(4)
    for _ in range(20):
        position = rng.normal(size=3)
        orientation = rng.normal(size=4)
        orientation /= np.linalg.norm(orientation)
        every = gripper_prisms(position, orientation, 0.05)
        pads = gripper_prisms(position, orientation, 0.05, palm=False)
        assert len(every) == 3 and len(pads) == 2
        for a, b in zip(pads, every[:2], strict=True):
            np.testing.assert_array_equal(a.polygon, b.polygon)
            assert (a.bottom, a.top) == (b.bottom, b.top)


@pytest.mark.parametrize(
    "shape, size", [("box", [0.1, 0.2, 0.05]), ("cylinder", [0.04, 0.1]), ("sphere", [0.03])]
)
def test_inside_is_a_negative_distance_bit_for_bit(shape, size):
    rng = np.random.default_rng(5)
    half = np.array(
        size if shape == "box" else [size[0], size[0], size[-1] / 2 if shape == "cylinder" else size[0]]
    )
    points = rng.uniform(-1.5, 1.5, size=(20000, 3)) * half
    if shape == "box":  # points on the faces and edges, where a strict test may differ from a rounded one
        points[:3000] = np.sign(points[:3000]) * half / 2 * (1 + (rng.integers(0, 2, size=(3000, 3)) == 0))
    np.testing.assert_array_equal(
        primitive_inside(shape, size, points), primitive_distances(shape, size, points) < 0
    )
