"""The render farm: the pinhole model matches the renderer, ids keep their colours in every view, hidden path
parts are drawn differently, and a worker frozen mid-request costs a retry on another worker, not the step."""

from __future__ import annotations

import signal

import numpy as np
import pybullet as pb
import pytest

from services.cli.supervisor import Supervisor
from services.render.renderer import SceneMirror
from shared import framing, keys, palette, tasks
from shared.cameras import Camera, load_views
from shared.config import PROJECT_ROOT
from shared.imaging import decode_png, set_of_marks
from shared.messages import (
    BodySpec,
    DecideRequest,
    FilterRequest,
    HealthRequest,
    Pose,
    Proposal,
    RenderRequest,
    ResetRequest,
    SceneSpec,
    Segment,
)
from shared.settings.project import load_project_config
from shared.sim import cell
from shared.sim.world import World

from .conftest import system_overrides

VIEWS = load_views()
W, H = 320, 240
MARKER = np.array([0.0, 0.18, 0.75])


def _scene(*extra: BodySpec) -> SceneSpec:
    joints = [float(q) for q in tasks.home_joints(np.array(cell.HOME_TCP))]
    return SceneSpec(task="hand_built", seed=0, bodies=[*cell.fixtures(), *extra], robot_joints=joints)


@pytest.fixture
def mirror():
    scene = _scene(
        BodySpec(
            name="marker",
            shape="sphere",
            size=[0.02],
            color=(1.0, 0.0, 1.0, 1.0),
            mass=0.01,
            pose=Pose(position=tuple(MARKER)),
        )
    )
    m = SceneMirror("tiny")
    m.load(scene)

    state = World(scene, gravity=False)
    try:
        m.apply(state.snapshot("e", 1))
    finally:
        state.close()
    yield m
    m.close()


def _segment(cid: int, start, end) -> Segment:
    waypoints = np.linspace(start, end, 12)
    return Segment(id=cid, waypoints=waypoints, orientations=np.tile([1.0, 0, 0, 0], (12, 1)))


@pytest.mark.parametrize("view", sorted(VIEWS))
def test_a_known_point_lands_on_its_projected_pixel(mirror, view):
    """The renderer gets the Camera's own matrices: the marker's silhouette is centred on Camera.project()."""
    camera = mirror.camera(VIEWS[view], W, H)  # the view as the farm frames it
    pixels, _ = camera.project(MARKER[None, :])
    if not (
        0 <= pixels[0, 0] < W and 0 <= pixels[0, 1] < H
    ):  # the close-up looks elsewhere: the same eye at it
        camera = Camera(framing.aim(VIEWS[view], framing.sphere_points(MARKER, 0.1), W, H), W, H)
    world = mirror.world
    away = np.array(cell.HOME_REFERENCE) + [
        np.pi,
        -0.4,
        0.0,
        0.0,
        0.0,
        0.0,
    ]  # the arm turned away from the table
    world.set_joints(away)
    _, _, _, _, segmentation = pb.getCameraImage(
        W,
        H,
        camera.view_list,
        camera.projection_list,
        renderer=pb.ER_TINY_RENDERER,
        physicsClientId=world.client,
    )
    mask = np.asarray(segmentation).reshape(H, W) == world.ids["marker"]
    expected, depth = camera.project(MARKER[None, :])
    assert depth[0] > 0
    assert mask.sum() > 25, f"view {view}: the marker should be in full view ({mask.sum()} pixels)"
    rows, cols = np.nonzero(mask)
    # Pixel centres are at +0.5: the silhouette of pixel (c, r) covers [c, c+1) x [r, r+1).
    assert np.hypot(cols.mean() + 0.5 - expected[0, 0], rows.mean() + 0.5 - expected[0, 1]) < 1.0


def test_each_candidate_has_the_same_colour_in_every_view(mirror):
    # Inside the scene's workspace (the marker and the TCP), which the default views frame.
    segments = [
        _segment(1, (-0.06, 0.02, 0.92), (-0.07, 0.12, 0.78)),
        _segment(2, (0.0, 0.02, 0.92), (0.02, 0.2, 0.8)),
        _segment(3, (0.06, 0.02, 0.92), (0.08, 0.08, 0.78)),
    ]
    seen = 0
    for view, spec in VIEWS.items():
        image = decode_png(mirror.render(spec, W, H, segments, marks=False, axes=[])).astype(int)
        camera = mirror.camera(spec, W, H)
        for segment in segments:
            ((u, v),) = np.round(camera.project(segment.waypoints[-1][None, :])[0]).astype(int)
            if not (4 <= u < W - 4 and 4 <= v < H - 4):
                continue
            patch = image[v - 2 : v + 3, u - 2 : u + 3].reshape(-1, 3)
            colour = np.array(palette.colour_rgb(segment.id))
            assert np.any(np.all(np.abs(patch - colour) <= 3, axis=1)), (view, segment.id)
            seen += 1
    assert seen >= 20  # most endpoints are in frame in most views


def test_hidden_parts_of_a_path_are_drawn_thin_and_dashed():
    wall = BodySpec(
        name="wall",
        shape="box",
        size=[0.14, 0.02, 0.25],
        color=(0.3, 0.3, 0.3, 1.0),
        pose=Pose(position=(0.14, 0.25, 0.82)),
    )
    m = SceneMirror("tiny")
    try:
        scene = _scene(wall)
        m.load(scene)

        source = World(scene, gravity=False)
        m.apply(source.snapshot("e", 1))
        source.close()
        path = _segment(2, (-0.25, 0.12, 0.78), (0.30, 0.12, 0.78))
        spec = VIEWS[1]  # the front view looks at the path through the wall's right half
        image = decode_png(m.render(spec, W, H, [path], marks=False, axes=[])).astype(int)
        camera = m.camera(spec, W, H)
        colour = np.array(palette.colour_rgb(2))

        def ink(x0: float, x1: float) -> float:
            xs = np.linspace(x0, x1, 40)
            points = np.column_stack([xs, np.full_like(xs, 0.12), np.full_like(xs, 0.78)])
            pixels = np.round(camera.project(points)[0]).astype(int)
            hits = 0
            for u, v in pixels:
                patch = image[v - 1 : v + 2, u - 1 : u + 2].reshape(-1, 3)
                hits += int(np.sum(np.all(np.abs(patch - colour) <= 40, axis=1)))
            return hits / len(pixels)

        visible = ink(-0.22, -0.05)
        hidden = ink(0.10, 0.18)
        assert visible > 3.0  # a 3-px line fills most of each 3x3 patch
        assert hidden < visible / 2.5  # behind the wall: a 1-px dashed line
    finally:
        m.close()


def test_set_of_marks_numbers_the_movable_bodies_in_scene_order():
    scene = tasks.load_task("sponge_stacking").reset(0)
    assert set_of_marks(scene) == [(1, "yellow_sponge", "yellow sponge"), (2, "blue_sponge", "blue sponge")]


@pytest.mark.slow
async def test_a_frozen_worker_costs_a_retry_on_another_worker_not_the_step(tmp_path):
    """A render worker frozen mid-step costs a retry on another worker, not the step. Slow: every service as
    its own process under ag up's supervisor, an episode through them, a worker frozen past its render
    deadline."""
    overrides = system_overrides(tmp_path, "render.timeout_s=2.0")
    config, path = load_project_config(PROJECT_ROOT / "configs" / "default.toml", overrides)
    supervisor = Supervisor(config, path, overrides)
    await supervisor.start()
    frozen = None
    try:
        await supervisor.wait_ready(120)
        bus = supervisor.hub
        reset = await bus.request(
            keys.TWIN_RESET.key("c0", "main"),
            keys.TWIN_RESET,
            ResetRequest(episode_id="e", task="sponge_stacking", seed=0),
            30,
        )
        here = np.array(reset.state.tcp.position)
        filtered = await bus.request(
            keys.TWIN_FILTER.key("c0", "main"),
            keys.TWIN_FILTER,
            FilterRequest(
                episode_id="e",
                version=reset.state.version,
                stage=0,
                proposals=[
                    Proposal(id=1, target=tuple(here + [0.05, 0, -0.05])),
                    Proposal(id=2, target=tuple(here + [-0.05, 0.03, -0.05])),
                ],
            ),
            30,
        )
        request = DecideRequest(
            episode_id="e",
            step=0,
            version=reset.state.version,
            task=tasks.load_task("sponge_stacking").context(0),
            segments=[o.segment for o in filtered.outcomes if o.segment is not None],
            evaluators=["oracle"],
        )
        decide = keys.FUSION_DECIDE.key("c0", "main")
        first = await bus.request(decide, keys.FUSION_DECIDE, request, 60)
        assert first.chosen is not None
        frozen = next(c for c in supervisor.children if c.service == "render" and c.instance == "w0")
        frozen.process.send_signal(signal.SIGSTOP)  # frozen: its liveliness token stays for the 10 s lease
        second = await bus.request(decide, keys.FUSION_DECIDE, request, 60)
        assert second.chosen == first.chosen
        assert {v.view for v in second.views if v.rank_score is not None} == set(range(1, 9))
        health = await bus.request(
            keys.health("fusion").key("c0", "main"), keys.health("fusion"), HealthRequest(), 5
        )
        assert health.detail["render_retries"] >= 1
    finally:
        if frozen is not None:
            frozen.process.send_signal(signal.SIGCONT)
        await supervisor.stop()


def test_no_image_carries_the_goal_orientation():
    """Two tasks that differ only in the orientation their place stage truly needs (the yellow sponge square to the
    blue one, or turned a quarter): the loop's requests carry no goal, the twin's segments (before any relation is
    judged) are the same, and every view is the same image, bodies' axes drawn. The answer is the evaluator's to
    judge, not the renderer's to show."""
    from services.cli.reference import ReferenceSolver
    from services.twin.twin import DigitalTwin
    from shared.settings.twin import TwinConfig

    # What a render request can carry: no field for a target orientation.
    assert set(RenderRequest.model_fields) == {"episode_id", "version", "views", "segments", "width", "height", "marks", "axes", "inset"}  # fmt: skip
    assert not {name for name in DecideRequest.model_fields if "goal" in name or "target" in name}
    base = tasks.load_task("sponge_stacking")
    stages = [s.model_copy() for s in base.stages]
    stages[1] = stages[1].model_copy(update={"yaw_offset_deg": 90.0})
    turned = base.model_copy(update={"stages": stages})
    images, truths, orientations = [], [], []
    for task in (base, turned):
        twin = DigitalTwin(TwinConfig(), "c0", b"k" * 32)
        try:
            scene = task.reset(3)
            twin.start("ep", task, scene)
            ReferenceSolver(twin)._grasp(0, task.stages[0])
            state = twin.snapshot()
            truths.append(tasks.true_relation(task, 1, scene, state))
            here = np.array(state.tcp.position)
            proposals = [
                Proposal(id=k, target=tuple(here + [0.04 * k - 0.06, 0.03, 0.05])) for k in (1, 2, 3)
            ]
            reply = twin.filter(
                FilterRequest(episode_id="ep", version=twin.version, stage=1, proposals=proposals)
            )
            segments = [o.segment for o in reply.outcomes if o.segment is not None]
            orientations.append(np.concatenate([s.orientations for s in segments]))
            mirror = SceneMirror("tiny")
            try:
                mirror.load(scene)
                mirror.apply(state)
                axes = [task.stages[1].object, task.stages[1].required_target()]
                images.append(
                    [mirror.render(VIEWS[v], W, H, segments, marks=True, axes=axes) for v in sorted(VIEWS)]
                )
            finally:
                mirror.close()
        finally:
            twin.close()
    assert truths[0] != truths[1]  # what is right differs ...
    np.testing.assert_array_equal(*orientations)  # ... the segments do not turn toward it ...
    assert images[0] == images[1]  # ... and what the evaluator sees does not
