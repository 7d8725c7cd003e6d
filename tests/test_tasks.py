"""The eight tasks: task files that validate (and bad ones refused naming the file and field), seeded resets,
success predicates false at reset and true after the scripted reference solution (which drives the twin only
through filter and validate), and the task semantics the filter and the gate enforce (a maze keeps the turtle low,
a drawer moves only along its joint, a piece only drops into its slot when turned to it, a pour tilts by rigid
transfer). ``ag check-tasks`` runs the reference solutions over 20 seeds; here a few seeds per task."""

from __future__ import annotations

import io
import json
import math
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pybullet as pb
import pytest

from services.cli import check_tasks
from services.cli.reference import ReferenceSolver, solve
from services.evaluator.signals import predict_signals
from services.twin.twin import DigitalTwin
from shared import tasks
from shared.errors import TaskError
from shared.geometry import quat_angle, quat_from_yaw, quat_multiply, quat_to_matrix, rigid_transfer
from shared.messages import FilterRequest, Proposal, ValidateRequest
from shared.settings.twin import TwinConfig
from shared.sim.world import World

SECRET = b"t" * 32
TASKS = tasks.task_names()
FAST = [t for t in TASKS if t != "water_pouring"]


@pytest.fixture(scope="module")
def twin():
    t = DigitalTwin(TwinConfig(), "c0", SECRET)
    yield t
    t.close()


def _filter(twin: DigitalTwin, stage: int, target) -> object:
    request = FilterRequest(
        episode_id=twin.episode_id,
        version=twin.version,
        stage=stage,
        proposals=[Proposal(id=1, target=tuple(float(v) for v in target))],
    )
    return twin.filter(request).outcomes[0]


def _run_stages(twin: DigitalTwin, count: int) -> ReferenceSolver:
    solver = ReferenceSolver(twin)
    for index, stage in enumerate(twin.task.stages[:count]):
        getattr(solver, f"_{stage.kind}")(index, stage)
    return solver


# ------------------------------------------------------------------------------------------ task files
def test_the_eight_tasks_of_the_design_exist():
    assert set(TASKS) == {
        "tape_stacking",
        "sponge_stacking",
        "maze_navigation",
        "drawer_retrieval",
        "water_pouring",
        "slipper_arrangement",
        "waste_sorting",
        "shape_matching",
    }


@pytest.mark.parametrize("name", TASKS)
def test_reset_is_deterministic_by_seed_and_the_task_is_not_done_at_reset(name):
    task = tasks.load_task(name)
    a, b, c = task.reset(5), task.reset(5), task.reset(6)
    assert [x.pose for x in a.bodies] == [x.pose for x in b.bodies] and a.robot_joints == b.robot_joints
    assert [x.pose for x in a.bodies] != [x.pose for x in c.bodies]
    if a.particles is not None:
        assert a.particles.positions == b.particles.positions and len(a.particles.positions) >= 100
    world = World(a)
    try:
        poses = {n: world.pose(n) for n in world.movable()}
        ok, detail = tasks.succeeded(task, a, poses, None, world.particle_positions())
        assert not ok, detail
    finally:
        world.close()


@pytest.mark.parametrize("name", FAST)
@pytest.mark.parametrize("seed", [3, 11])
def test_the_reference_solution_achieves_the_task(twin, name, seed):
    run = solve(twin, name, seed)
    assert run.success, run.detail + "\n" + "\n".join(run.log)
    assert twin.task_success()


@pytest.mark.slow
def test_the_reference_solution_pours_the_water_into_the_bowl(twin):
    """The water-pouring reference solution pours the water into the bowl. Slow: 120 water particles simulated
    through a whole pour (each physics step ~4 ms)."""
    run = solve(twin, "water_pouring", 7)
    assert run.success, run.detail + "\n" + "\n".join(run.log)
    state = twin.snapshot()
    bowl = np.array(state.body("steel_bowl").position)
    inside = [p for p in state.particles if math.hypot(p[0] - bowl[0], p[1] - bowl[1]) < 0.086]
    assert len(inside) >= 0.8 * len(state.particles)


def test_check_tasks_prints_successes_per_task_as_json():
    out = io.StringIO()
    with redirect_stdout(out):
        code = check_tasks.main(
            ["--task", "sponge_stacking", "--task", "shape_matching", "--seeds", "2", "--json"]
        )
    assert code == 0
    assert json.loads(out.getvalue()) == {
        "sponge_stacking": {"successes": 2, "seeds": 2},
        "shape_matching": {"successes": 2, "seeds": 2},
    }


def test_check_tasks_refuses_an_unknown_task(capsys):
    assert check_tasks.main(["--task", "juggling", "--json"]) == 2
    assert "juggling" in capsys.readouterr().err


# ------------------------------------------------------------------------------------ bad task files
GOOD = """
name = "bad"
instruction = "x"
[[objects]]
name = "cube"
label = "cube"
shape = "box"
size = [0.05, 0.05, 0.05]
graspable = true
x = [0.0, 0.1]
y = [0.0, 0.1]
[[objects]]
name = "base"
label = "base"
shape = "box"
size = [0.08, 0.08, 0.02]
x = [-0.3, -0.2]
y = [0.0, 0.1]
[[stages]]
name = "grasp"
description = "grasp"
kind = "grasp"
object = "cube"
[[stages]]
name = "place"
description = "place"
kind = "place"
object = "cube"
target = "base"
[[success]]
kind = "stacked"
top = "cube"
bottom = "base"
"""


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        pytest.param(('target = "base"', 'target = "plinth"'), "stages.1.target", id="unknown-reference"),
        pytest.param(('target = "base"\n', ""), "stages.1", id="place-without-target"),
        pytest.param(
            ("size = [0.05, 0.05, 0.05]", "size = [0.05, 0.05]"), "objects.0.box.size", id="box-size"
        ),
        pytest.param(('kind = "stacked"', 'kind = "levitating"'), "success.0", id="unknown-predicate"),
        pytest.param(('bottom = "base"', 'bottom = "moon"'), "success.0.bottom", id="predicate-reference"),
        pytest.param(
            ("graspable = true", "graspable = true\nwobble = 3"), "objects.0.box.wobble", id="unknown-key"
        ),
        pytest.param(("x = [0.0, 0.1]", "x = [0.1, 0.0]"), "objects.0.box", id="inverted-range"),
        pytest.param(
            (
                'shape = "box"\nsize = [0.08, 0.08, 0.02]',
                'shape = "ring"\nouter_radius = 0.02\ninner_radius = 0.03\nheight = 0.02',
            ),
            "objects.1.ring",
            id="ring-radii",
        ),
        pytest.param(
            ('name = "grasp"', 'name = "grasp"\nrelative_to = "x"'),
            "stages.0.relative_to",
            id="stage-unknown-key",
        ),
        pytest.param(
            (
                'instruction = "x"',
                'instruction = "x"\n[particles]\nname = "water"\nlabel = "w"\ncontainer = "cube"\ncount = 10\nradius = 0.004',
            ),
            "particles.container",
            id="particles-not-in-a-cup",
        ),
    ],
)
def test_a_bad_task_file_is_refused_naming_the_file_and_the_field(tmp_path: Path, edit, field):
    text = GOOD.replace(*edit, 1)
    assert text != GOOD
    (tmp_path / "bad.toml").write_text(text)
    with pytest.raises(TaskError) as error:
        tasks.load_task("bad", directory=tmp_path)
    assert str(tmp_path / "bad.toml") in str(error.value)
    assert field in str(error.value)


def test_the_good_example_loads(tmp_path: Path):
    (tmp_path / "bad.toml").write_text(GOOD)
    assert tasks.load_task("bad", directory=tmp_path).stages[1].contact == "base"


def test_a_compound_with_more_parts_than_pybullet_takes_is_refused(tmp_path: Path):
    parts = ",\n".join(
        f'{{ shape = "box", size = [0.01, 0.01, 0.01], position = [{k * 0.01}, 0, 0] }}' for k in range(17)
    )
    text = GOOD.replace(
        'shape = "box"\nsize = [0.08, 0.08, 0.02]',
        f'shape = "compound"\nenvelope_size = [0.2, 0.02, 0.02]\nparts = [\n{parts}\n]',
    )
    (tmp_path / "bad.toml").write_text(text)
    with pytest.raises(TaskError, match=r"objects\.1\.compound: .*at most 16"):
        tasks.load_task("bad", directory=tmp_path)


# --------------------------------------------------------------------------------- semantics enforced
def test_the_maze_keeps_the_turtle_low_so_it_cannot_be_lifted_over_the_walls(twin):
    twin.reset("maze", "maze_navigation", 2)
    _run_stages(twin, 1)
    assert twin.world.attached == "turtle"
    here = np.array(twin.snapshot().tcp.position)
    # 35 mm of lift are allowed (the walls are 50 mm high): a rise is cut where it would exceed that.
    over_the_wall = _filter(twin, 1, here + [0.0, 0.0, 0.1])
    assert over_the_wall.reason == "prefix:lifted:turtle@4"
    assert over_the_wall.segment.waypoints[-1][2] - here[2] <= 0.035
    low = _filter(twin, 1, here + [0.08, 0.0, 0.005])
    assert low.reason == "ok"
    into_the_wall = _filter(twin, 1, here + [0.0, 0.12, 0.005])  # toward the back wall of the start corridor
    assert "collision:maze" in into_the_wall.reason


def test_a_held_drawer_moves_only_along_its_joint_and_within_its_travel(twin):
    twin.reset("drawer", "drawer_retrieval", 1)
    _run_stages(twin, 1)
    assert twin.world.attached == "drawer"
    goal = twin.stage_goal(1)
    axis = (goal.tcp_position - np.array(twin.snapshot().tcp.position)) / 0.17
    here = np.array(twin.snapshot().tcp.position)
    assert _filter(twin, 1, goal.tcp_position).reason == "ok"
    sideways = _filter(twin, 1, here + np.cross([0, 0, 1], axis) * 0.05)
    assert "detached:drawer" in sideways.reason
    too_far = _filter(twin, 1, here + axis * 0.26)
    assert too_far.status == "prefix" and "joint_limit:drawer" in too_far.reason
    pushed_in = _filter(twin, 1, here - axis * 0.05)
    assert "joint_limit:drawer" in pushed_in.reason


def test_opening_the_drawer_carries_the_screwdriver_and_is_judged_by_the_joint(twin):
    twin.reset("drawer", "drawer_retrieval", 4)
    before = twin.world.pose("screwdriver")[0]
    _run_stages(twin, 2)
    state = twin.snapshot()
    assert 0.16 < state.body("drawer").joint < 0.18
    moved = np.linalg.norm(np.array(state.body("screwdriver").position) - before)
    assert moved > 0.12  # it rode out with the drawer
    ok, detail = tasks.succeeded(
        twin.task, twin.scene, {n: twin.world.pose(n) for n in twin.world.movable()}, None
    )
    assert not ok and "drawer open 1" in detail and "screwdriver not on mat" in detail


def test_a_piece_turned_away_from_its_slot_does_not_drop_in(twin):
    twin.reset("shape", "shape_matching", 0)
    solver = _run_stages(twin, 1)
    solver.rise(1, solver.safe_height(1))
    goal = twin.stage_goal(1)
    # The right place, but turned 30 degrees: segments built without the stage's orientation target.
    turned = quat_multiply(quat_from_yaw(math.radians(30)), goal.tcp_orientation)
    here = np.array(twin.snapshot().tcp.position)
    above = np.array([goal.tcp_position[0], goal.tcp_position[1], here[2]])
    for target, gripper in ((above, "none"), (goal.tcp_position, "open")):
        segment = twin.interpolate(Proposal(id=1, target=tuple(target)), *twin.world.tcp(), turned)
        reply = twin.validate(
            ValidateRequest(
                episode_id=twin.episode_id, version=twin.version, segment=segment, gripper=gripper
            )
        )
        assert reply.ok, reply.reason
    ok, detail = tasks.succeeded(
        twin.task, twin.scene, {n: twin.world.pose(n) for n in twin.world.movable()}, None
    )
    assert not ok
    assert "bar" in detail and "not down in the slot" in detail.split(";")[0], detail
    assert solver.moves >= 3


@pytest.mark.slow
def test_the_pour_target_is_the_cup_tilted_toward_the_bowl_by_rigid_transfer():
    """Slow: the reference solution grasps the cup and carries it to the bowl first, 120 water particles simulated
    on the way (about 10 s)."""
    task = tasks.load_task("water_pouring")
    twin = DigitalTwin(TwinConfig(), "c0", SECRET)
    try:
        twin.reset("pour", "water_pouring", 1)
        _run_stages(twin, 2)
        state = twin.snapshot()
        goal = twin.stage_goal(2)
        cup = np.array(state.body("green_cup").position)
        bowl = np.array(state.body("steel_bowl").position)
        axis = quat_to_matrix(goal.object_orientation)[:, 2]
        assert math.degrees(math.acos(axis[2])) == pytest.approx(task.stages[2].tilt_deg, abs=1e-6)
        toward = (bowl - cup)[:2] / np.linalg.norm((bowl - cup)[:2])
        assert float(axis[:2] @ toward) > 0.9  # tilted toward the bowl
        expected = rigid_transfer(goal.object_orientation, np.array(state.grasp.orientation))  # paper Eq. 4
        assert quat_angle(goal.tcp_orientation, expected) < 1e-9
        signals = predict_signals(task, 2, twin.scene, state, goal, goal.tcp_position, goal.tcp_orientation)
        assert signals.task_complete and signals.gripper == "none"
        early = predict_signals(
            task, 2, twin.scene, state, goal, goal.tcp_position, np.array(state.tcp.orientation)
        )
        assert not early.task_complete
    finally:
        twin.close()


def _raw(world: World) -> tuple:
    c = world.client
    bodies = tuple(
        (pb.getBasePositionAndOrientation(i, physicsClientId=c), pb.getBaseVelocity(i, physicsClientId=c))
        for i in range(pb.getNumBodies(physicsClientId=c))
    )
    joints = tuple(
        tuple(pb.getJointState(i, j, physicsClientId=c)[:2])
        for i in range(pb.getNumBodies(physicsClientId=c))
        for j in range(pb.getNumJoints(i, physicsClientId=c))
    )
    return bodies, joints, world.attached, world.gripper_closed


def test_a_rejected_pull_restores_the_drawer_joint_exactly(twin):
    twin.reset("drawer", "drawer_retrieval", 2)
    _run_stages(twin, 1)
    before, version = _raw(twin.world), twin.version
    goal = twin.stage_goal(1)
    segment = _filter(twin, 1, goal.tcp_position).segment
    # The same pull, then down into the table: rejected at the end, after the drawer moved.
    waypoints = np.vstack([segment.waypoints, segment.waypoints[-1] + [0, 0, -0.08]])
    orientations = np.vstack([segment.orientations, segment.orientations[-1:]])
    reply = twin.validate(
        ValidateRequest(
            episode_id=twin.episode_id,
            version=version,
            segment=segment.model_copy(update={"waypoints": waypoints, "orientations": orientations}),
        )
    )
    assert not reply.ok
    assert twin.version == version and _raw(twin.world) == before


@pytest.mark.slow
def test_a_rejected_pour_restores_every_particle_exactly():
    """A rejected pour restores every particle exactly. Slow: 120 water particles simulated through a pour
    before the rejection."""
    twin = DigitalTwin(TwinConfig(), "c0", SECRET)
    try:
        twin.reset("pour", "water_pouring", 3)
        _run_stages(twin, 1)
        before, version = _raw(twin.world), twin.version
        here = np.array(twin.snapshot().tcp.position)
        segment = twin.interpolate(Proposal(id=1, target=tuple(here + [0, 0, -0.2])), *twin.world.tcp(), None)
        reply = twin.validate(ValidateRequest(episode_id=twin.episode_id, version=version, segment=segment))
        assert not reply.ok and "table" in reply.reason
        assert twin.version == version and _raw(twin.world) == before
    finally:
        twin.close()


def test_a_mirror_applying_a_state_shows_the_drawer_and_the_water_where_the_twin_has_them(twin):
    for name, stages in (("drawer_retrieval", 2), ("water_pouring", 0)):
        twin.reset("m", name, 0)
        _run_stages(twin, stages)
        state = twin.snapshot()
        mirror = World(twin.scene, gravity=False)
        try:
            mirror.apply(state)
            for body in state.bodies:
                np.testing.assert_allclose(mirror.pose(body.name)[0], body.position, atol=1e-9)
            np.testing.assert_allclose(
                mirror.particle_positions().reshape(-1, 3), np.array(state.particles).reshape(-1, 3)
            )
        finally:
            mirror.close()


class _WithoutRigidTransfer(ReferenceSolver):
    """The reference solution as AG-RCRM runs it: no relation reaches the twin, so nothing held is turned (the
    grasp's alignment stays, it is the twin's own convention)."""

    def relation(self, stage: int) -> None:
        return None


@pytest.mark.parametrize(
    ("name", "seed", "failure"),
    [
        pytest.param("maze_navigation", 3, "collision:maze", id="maze-turtle-stuck-at-the-narrow-passage"),
        pytest.param("waste_sorting", 3, "toothpaste", id="waste-tube-across-the-narrow-bin"),
        pytest.param("tape_stacking", 3, "collision:holder", id="tape-pads-on-the-holders-posts"),
    ],
)
def test_the_held_objects_orientation_decides_the_task(twin, name, seed, failure):
    # With its relation the reference solution succeeds (test_the_reference_solution_achieves_the_task); the same
    # script without it fails where the orientation matters, and nowhere else.
    twin.reset("rcrm", name, seed)
    solver = _WithoutRigidTransfer(twin)
    try:
        solver.run()
        ok, detail = twin.task_outcome()
    except Exception as error:  # the script's own failure: a move the filter or the gate refused
        ok, detail = False, str(error)
    assert not ok and failure in detail, detail
    assert twin.world.attached is None or name in ("maze_navigation", "tape_stacking")


def test_a_tube_lying_across_the_bins_opening_is_not_inside_it():
    task = tasks.load_task("waste_sorting")
    scene = task.reset(0)
    bin_pose = next(b.pose for b in scene.bodies if b.name == "general_bin")
    bin_yaw = math.atan2(*reversed(quat_to_matrix(np.array(bin_pose.orientation))[:2, 0]))
    inside = np.array(bin_pose.position) + np.array([0.0, 0.0, -0.03])  # near the floor, at the centre

    def judged(yaw: float) -> tuple[bool, str]:
        poses = {b.name: (np.array(b.pose.position), np.array(b.pose.orientation)) for b in scene.bodies}
        poses["toothpaste"] = (inside, quat_from_yaw(bin_yaw + yaw))
        poses["tissue_pack"] = (np.array(bin_pose.position), np.array(bin_pose.orientation))  # out of the way
        result = tasks.succeeded(task, scene, poses, None)
        return result[0], result[1].split("; ")[-1]

    along, across = judged(0.0), judged(math.radians(90))
    assert "toothpaste inside general_bin" in along[1], along
    assert across == (False, "toothpaste inside but not fitting general_bin"), across
