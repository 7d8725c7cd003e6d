"""The visual prompt a model reads: labels that never collide, candidates counted legible only when they can be read
(a candidate behind the arm is not), views framed on the work from their own eyes, and the paper's fixed views one
setting away."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from services.cli.bench import legibility as bench
from services.render.labels import LabelRequest, Marker, colliding_pairs, place_labels
from services.render.legibility import MIN_ANGLE_DEG, MIN_END_SEPARATION_PX, read_view, screen_geometry
from services.render.overlay import LABEL_PAD, LABEL_SCALE, LABEL_THICKNESS, _text_size
from services.render.renderer import SceneMirror
from shared import framing, palette, tasks
from shared.cameras import Camera, ViewSpec, load_views
from shared.config import PROJECT_ROOT
from shared.imaging import decode_png
from shared.messages import Segment
from shared.settings.project import load_project_config
from shared.sim.bullet import pb
from shared.sim.world import World

W, H = 640, 480
PAPER = PROJECT_ROOT / "configs" / "views-paper.toml"


def _segment(cid: int, start, end, n: int = 12) -> Segment:
    return Segment(id=cid, waypoints=np.linspace(start, end, n), orientations=np.tile([1.0, 0, 0, 0], (n, 1)))


def _fan(state, count: int, length: float) -> list[Segment]:
    """``count`` candidates from the TCP, ``length`` metres long: their endpoints crowd within a few pixels."""
    here = np.array(state.tcp.position)
    out = []
    for k in range(count):
        angle = 2 * math.pi * k / count
        out.append(_segment(k + 1, here, here + length * np.array([math.cos(angle), math.sin(angle), -0.3])))
    return out


# ------------------------------------------------------------------------------------------------- labels
def test_crowded_anchors_get_labels_that_never_collide_and_stay_in_the_frame():
    size = _text_size("T8", LABEL_SCALE, LABEL_THICKNESS, LABEL_PAD)[:2]
    # Eight endpoints inside 6 px, twice: in the middle and jammed into a corner of the frame.
    for cx, cy in ((320.0, 240.0), (4.0, 3.0)):
        requests = [
            LabelRequest(f"T{k + 1}", Marker(cx + 3 * math.cos(k), cy + 3 * math.sin(k), 8), *size)
            for k in range(8)
        ]
        tcp = Marker(cx + 1, cy + 1, 10)
        placements = place_labels(requests, [tcp], W, H)
        assert colliding_pairs(placements) == (0, 28)
        for p in placements:
            assert p.clear and p.box.inside(W, H)
            assert not p.box.touches_circle(tcp.x, tcp.y, tcp.radius)
            for r in requests:
                assert not p.box.touches_circle(r.anchor.x, r.anchor.y, r.anchor.radius)
        assert sum(p.leader for p in placements) >= 4  # the crowd is too tight for eight adjacent labels
        assert [p.key for p in placements] == [r.key for r in requests]


def test_a_frame_too_small_for_every_label_says_so_instead_of_hiding_it():
    requests = [LabelRequest(f"T{k}", Marker(20, 15, 4), 30, 18) for k in range(1, 9)]
    placements = place_labels(requests, [], 64, 48)
    assert any(not p.clear for p in placements)
    assert colliding_pairs(placements)[0] > 0  # what the benchmark then counts


def test_crowded_endpoints_in_a_real_render_get_clear_labels_inside_the_frame(sponge):
    mirror, _, state = sponge
    segments = _fan(state, 8, 0.03)  # 3 cm candidates: endpoints a few pixels apart in the wide views
    spec = ViewSpec.model_validate(
        load_views(PAPER)[1].model_dump()
    )  # the paper's front view: the tightest crowd
    camera = mirror.camera(spec, W, H)
    ends, _ = camera.project(np.array([s.waypoints[-1] for s in segments]))
    assert np.max(np.linalg.norm(ends - ends.mean(axis=0), axis=1)) < 15
    lo, hi = mirror.workspace
    view, reading = read_view(mirror, spec, W, H, segments, True, (lo, hi))
    assert reading.label_pairs == len(view.drawn.labels) * (len(view.drawn.labels) - 1) // 2
    assert reading.colliding_pairs == 0 and reading.labels_outside == 0
    assert all(c.label_clear for c in reading.candidates)
    # The label boxes the report names are where the label colour was drawn.
    for c in view.drawn.candidates:
        box = c.label.box
        patch = view.image[box.y0 : box.y1, box.x0 : box.x1].reshape(-1, 3).astype(int)
        share = np.mean(np.all(np.abs(patch - palette.colour_rgb(c.id)) <= 2, axis=1))
        assert share > 0.4, (c.id, share)


# ---------------------------------------------------------------------------------------------- legibility
def _behind_the_arm(mirror: SceneMirror, spec: ViewSpec) -> Segment:
    """A candidate whose endpoint lies 12 cm behind the arm's forearm on the camera's line of sight."""
    world = mirror.world
    camera = mirror.camera(spec, W, H)
    eye = np.asarray(spec.eye)
    forearm = next(i for i, name in world.link_names.items() if name == "link_3")
    lo, hi = pb.getAABB(world.robot, forearm, physicsClientId=world.client)
    centre = (np.array(lo) + np.array(hi)) / 2  # on the forearm's axis
    ray = (centre - eye) / np.linalg.norm(centre - eye)
    end = centre + 0.12 * ray
    start = end + np.array([0.0, 0.0, -0.12])  # it rises into hiding from below the arm
    pixels, _ = camera.project(np.array([start, end]))
    assert np.all((pixels >= 0) & (pixels < [W, H]))
    return _segment(1, start, end)


def test_a_candidate_hidden_behind_the_arm_is_not_legible(sponge):
    # Judged from 12 px of path: what this test is about is the occlusion, not the length (tested below).
    mirror, _, _ = sponge
    spec = ViewSpec(id=9, name="test", eye=(0.0, 1.3, 1.4), target=(0.0, -0.1, 1.0), fov_deg=45)
    segment = _behind_the_arm(mirror, spec)
    _, reading = read_view(mirror, spec, W, H, [segment], False, mirror.workspace, min_path_px=12)
    (candidate,) = reading.candidates
    assert candidate.in_frame and candidate.path_px >= 12 and candidate.label_clear
    assert candidate.hidden_by == "robot" and not candidate.legible
    # The same candidate 12 cm in front of the forearm instead of behind it is legible: the check can pass.
    ray = segment.waypoints[-1] - np.asarray(spec.eye)
    shift = -0.24 * ray / np.linalg.norm(ray)
    in_front = _segment(1, segment.waypoints[0] + shift, segment.waypoints[-1] + shift)
    _, clear = read_view(mirror, spec, W, H, [in_front], False, mirror.workspace, min_path_px=12)
    assert clear.candidates[0].hidden_by is None and clear.candidates[0].legible


def test_a_short_path_is_not_legible_and_a_grasp_inside_its_object_is_not_hidden(sponge):
    mirror, _, state = sponge
    spec = load_views(PAPER)[1]
    sponge_centre = np.array(state.body("yellow_sponge").position)
    segments = [
        _segment(1, sponge_centre + [0, 0, 0.12], sponge_centre + [0, 0, 0.002]),  # down into the sponge
        _segment(2, np.array(state.tcp.position), np.array(state.tcp.position) + [0.004, 0, 0]),  # 4 mm
    ]
    _, reading = read_view(mirror, spec, W, H, segments, False, mirror.workspace, min_path_px=12)
    into, tiny = reading.candidates
    assert into.hidden_by is None and into.legible  # the sponge's own faces do not hide a grasp inside it
    assert tiny.path_px < 12 and not tiny.legible


def _length_for(camera: Camera, start: np.ndarray, direction: np.ndarray, pixels: float) -> float:
    """How many metres along ``direction`` from ``start`` draw ``pixels`` of path in ``camera`` (near the start)."""
    a, b = camera.project(np.array([start, start + 0.01 * direction]))[0]
    return 0.01 * pixels / float(np.linalg.norm(b - a))


def test_the_path_threshold_decides_and_the_reading_says_which_it_used(sponge):
    mirror, _, state = sponge
    spec = load_views(PAPER)[1]
    here = np.array(state.tcp.position)
    along = np.array([1.0, 0.0, 0.0])
    length = _length_for(mirror.camera(spec, W, H), here, along, 30.0)  # a path drawn ~30 px long
    segment = _segment(1, here, here + length * along)
    _, at_12 = read_view(mirror, spec, W, H, [segment], False, mirror.workspace, min_path_px=12)
    _, at_48 = read_view(mirror, spec, W, H, [segment], False, mirror.workspace)  # the default
    (short12,), (short48,) = at_12.candidates, at_48.candidates
    assert 20 < short12.path_px < 40 and short12.path_px == short48.path_px
    assert short12.min_path_px == 12 and short48.min_path_px == 48
    assert short12.legible and not short48.legible


def test_candidates_drawn_the_same_way_to_the_same_place_cannot_be_told_apart(sponge):
    mirror, _, state = sponge
    spec = load_views(PAPER)[1]
    camera = mirror.camera(spec, W, H)
    here = np.array(state.tcp.position)

    def towards(degrees: float) -> np.ndarray:
        return np.array([math.cos(math.radians(degrees)), math.sin(math.radians(degrees)), 0.0])

    length = _length_for(camera, here, towards(0), 80.0)
    twins = [_segment(1, here, here + length * towards(0)), _segment(2, here, here + length * towards(1))]
    apart = _segment(3, here, here + length * towards(90))
    geometry = screen_geometry(camera, [*twins, apart])
    (_, _, angle1, end1, distinct1), (_, _, _, _, distinct2) = geometry[1], geometry[2]
    assert angle1 < MIN_ANGLE_DEG and end1 < MIN_END_SEPARATION_PX  # the pair is drawn on top of each other
    assert not distinct1 and not distinct2 and geometry[3][4]  # the third is told apart from both
    _, reading = read_view(mirror, spec, W, H, [*twins, apart], False, mirror.workspace, min_path_px=12)
    by_id = {c.id: c for c in reading.candidates}
    assert not by_id[1].legible and not by_id[2].legible and not by_id[1].distinct
    assert by_id[3].distinct and by_id[3].nearest_angle_deg >= MIN_ANGLE_DEG
    # Same direction, far-apart endpoints: two lines of different lengths can still be told apart.
    long = _segment(2, here, here + 3 * length * towards(1))
    assert screen_geometry(camera, [twins[0], long])[1][4]


def test_a_view_says_whether_the_stages_target_is_in_it(sponge):
    mirror, _, _ = sponge
    spec = load_views(PAPER)[1]
    _, seen = read_view(mirror, spec, W, H, [], False, mirror.workspace, target="yellow_sponge")
    assert seen.target_visible is True
    up = ViewSpec(
        id=9, name="sky", eye=(0.0, 0.0, 2.0), target=(0.0, 0.0, 3.0), up=(0.0, 1.0, 0.0), fov_deg=45
    )
    _, away = read_view(mirror, up, W, H, [], False, mirror.workspace, target="yellow_sponge")
    assert away.target_visible is False
    _, unnamed = read_view(mirror, spec, W, H, [], False, mirror.workspace)
    assert unnamed.target_visible is None


# ------------------------------------------------------------------------------------------------ framing
def test_workspace_framing_keeps_the_eye_and_fills_the_frame_with_the_workspace(sponge):
    mirror, _, _ = sponge
    lo, hi = mirror.workspace
    for spec in load_views().values():
        camera = mirror.camera(spec, W, H)
        assert camera.spec.eye == spec.eye  # same eye: the same occlusions as the view as written
        if spec.framing != "workspace":
            continue
        pixels, _ = camera.project(framing.corners(lo, hi))
        assert np.all((pixels >= -1) & (pixels <= [W + 1, H + 1])), spec.name  # the whole workspace in frame
        span = (pixels.max(axis=0) - pixels.min(axis=0)) / [W, H]
        assert span.max() > 0.9, spec.name  # edge to edge on its limiting side
        fill = framing.box_fill(camera, lo, hi)
        assert fill > 2 * framing.box_fill(Camera(load_views(PAPER)[spec.id], W, H), lo, hi), spec.name


def test_every_task_sees_the_top_view_the_same_way_up():
    """Framing re-aims the straight-down view per task; its horizontal up vector keeps the robot at the top."""
    top = next(v for v in load_views().values() if v.name == "top")
    for name in tasks.task_names():
        scene = tasks.load_task(name).reset(0)
        mirror = SceneMirror("tiny")
        try:
            mirror.load(scene)
            camera = mirror.camera(top, W, H)
            (base, plus_x), _ = camera.project(np.array([[0.0, -0.34, 0.7], [0.3, 0.0, 0.7]]))
            assert base[1] < H / 3, name  # the robot's base: at the top of the image
            assert plus_x[0] < W / 2, name  # +x: to the left, as in the paper's top view
        finally:
            mirror.close()
    paper = Camera(load_views(PAPER)[5], W, H)
    (base, plus_x), _ = paper.project(np.array([[0.0, -0.34, 0.7], [0.3, 0.0, 0.7]]))
    assert base[1] < H / 3 and plus_x[0] < W / 2


def test_the_close_up_follows_the_tcp(sponge):
    mirror, _, state = sponge
    spec = next(v for v in load_views().values() if v.framing == "tcp")
    for tcp in (np.array(state.tcp.position), np.array(state.tcp.position) + [0.2, -0.05, -0.1]):
        moved = state.model_copy(update={"tcp": state.tcp.model_copy(update={"position": tuple(tcp)})})
        mirror.apply(moved)
        camera = mirror.camera(spec, W, H)
        pixel = camera.project(tcp[None, :])[0][0]
        assert np.allclose(pixel, [W / 2, H / 2], atol=10.0)
        # follow_radius metres at the TCP span most of the frame's height
        above = camera.project((tcp + [0, 0, spec.follow_radius])[None, :])[0][0]
        assert 0.25 * H < abs(above[1] - pixel[1]) < 0.6 * H
    mirror.apply(state)


def test_the_paper_views_are_one_setting_away_and_render_as_written(sponge):
    mirror, _, _ = sponge
    config, _ = load_project_config(None, ['render.views_file="configs/views-paper.toml"'])
    paper = load_views(PROJECT_ROOT / config.render.views_file)
    assert sorted(paper) == list(range(1, 9))
    assert paper[1].eye == (0.0, 1.05, 1.45) and paper[5].eye == (0.0, 0.02, 2.05)
    for spec in paper.values():
        assert spec.framing == "fixed"
        camera = mirror.camera(spec, W, H)
        assert camera.view_list == Camera(spec, W, H).view_list
        assert camera.projection_list == Camera(spec, W, H).projection_list


def test_rendering_stays_deterministic_and_the_mask_does_not_change_the_colours(sponge):
    mirror, scene, state = sponge
    segments = _fan(state, 6, 0.08)
    spec = load_views()[1]
    first = mirror.render(spec, W, H, segments, True, ["yellow_sponge"])
    assert mirror.render(spec, W, H, segments, True, ["yellow_sponge"]) == first
    other = SceneMirror("tiny")  # another worker, its own client, same scene and state
    try:
        other.load(scene)
        other.apply(state)
        assert other.render(spec, W, H, segments, True, ["yellow_sponge"]) == first
    finally:
        other.close()
    masked = mirror.draw(spec, W, H, segments, True, ["yellow_sponge"], segmentation=True)
    assert np.array_equal(masked.image, decode_png(first))


def test_the_static_layer_composite_is_the_single_render():
    """Static bodies drawn in their own client and composited by depth give the pixels of one render of it all."""
    scene = tasks.load_task("shape_matching").reset(0)  # table, pedestal and the slotted board are static
    mirror = SceneMirror("tiny")
    plain = World(scene, gravity=False)
    try:
        mirror.load(scene)
        mirror.apply(plain.snapshot("e", 1))
        assert mirror.static is not None and set(mirror.static.names) == {"table", "pedestal", "board"}
        for spec in load_views().values():
            camera = mirror.camera(spec, W, H)
            _, _, rgba, _, _ = pb.getCameraImage(
                W, H, camera.view_list, camera.projection_list, renderer=pb.ER_TINY_RENDERER,
                physicsClientId=plain.client,
            )  # fmt: skip
            single = np.asarray(rgba, dtype=np.uint8).reshape(H, W, 4)[:, :, :3]
            drawn = mirror.draw(spec, W, H, [], False, []).image
            (u, v) = camera.project(np.array(plain.tcp()[0])[None, :])[0][0]
            rows, cols = np.ogrid[:H, :W]
            ring = (cols - u) ** 2 + (rows - v) ** 2 <= 11**2  # the TCP ring, the only overlay drawn here
            assert np.array_equal(drawn[~ring], single[~ring]), spec.name
    finally:
        plain.close()
        mirror.close()


# ------------------------------------------------------------------------------------------------ benchmark
def test_the_benchmark_prints_its_measures(capsys):
    code = bench.main(["--tasks", "sponge_stacking", "--scenes", "2", "--json"])
    result = json.loads(capsys.readouterr().out)
    assert {"label_overlap_rate", "legible_rate", "workspace_fill", "active_legible_rate"} <= result.keys()
    assert result["min_path_px"] == 48 and result["active_median_path_px"] > 0
    assert 0 <= result["active"]["indistinct_rate"] <= 1 and 0 <= result["active"]["target_visible_rate"] <= 1
    assert result["scenes"] == 2 and result["label_overlap_rate"] == 0.0
    assert 0 < result["legible_rate"] <= 1 and 0 < result["workspace_fill"] <= 1
    assert set(result["per_view"]) == {str(v) for v in range(1, 9)}
    assert code in (0, 1)
    # The default draws the detail inset, and the result says so and what it read.
    assert result["inset"]["enabled"] and result["inset"]["min_path_px"] == 48
    active = result["active"]
    assert 0 < active["inset_view_rate"] <= 1 and active["inset_zoom_median"] in result["inset"]["zooms"]
    assert 0 < active["by_inset_rate"] <= result["active_view_legible_rate"]


def test_per_stage_framing_refuses_an_unknown_stage_kind_or_other_view_ids_before_it_runs(capsys, tmp_path):
    """Bad input exits 2 before any scene is built (a known kind and views of the same ids run: the slow test
    below)."""
    code = bench.main(
        ["--tasks", "sponge_stacking", "--fine-views", "configs/views-close.toml", "--fine-stages", "grab"]
    )
    assert code == 2 and "--fine-stages: unknown stage kinds ['grab']" in capsys.readouterr().err
    first_view = Path("configs/views-close.toml").read_text().split("[[views]]")[:2]
    (tmp_path / "one-view.toml").write_text("[[views]]".join(first_view))
    code = bench.main(["--tasks", "sponge_stacking", "--fine-views", str(tmp_path / "one-view.toml")])
    assert code == 2 and "its view ids differ from [render] views_file's" in capsys.readouterr().err


@pytest.mark.slow
def test_per_stage_framing_draws_the_fine_stages_closer(capsys):
    """``--fine-views``: the grasp and place steps drawn with views that follow the TCP, the others as configured.
    Slow: the benchmark twice over a task's reference run (about 15 s)."""
    base = ["--tasks", "sponge_stacking", "--scenes", "2", "--json"]
    bench.main(base)
    plain = json.loads(capsys.readouterr().out)
    bench.main([*base, "--fine-views", "configs/views-close.toml"])
    fine = json.loads(capsys.readouterr().out)
    assert fine["fine_views"] == "configs/views-close.toml" and fine["fine_stages"] == [
        "grasp",
        "place",
        "place_into",
    ]
    assert plain["fine_stages"] is None and "fine_views" not in plain
    # Both of sponge_stacking's stages are fine (grasp, place): every view follows the TCP and shows less of the
    # workspace than the workspace-framed views do.
    assert fine["overall"]["workspace_shown"] < plain["overall"]["workspace_shown"]
