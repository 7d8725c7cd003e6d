"""The detail inset (issue 32): a crop of the same camera, planned for the candidates a view draws too short, pasted
where it hides least, never over what it magnifies; and labels placed outward, never on their own line."""

from __future__ import annotations

import contextlib
import itertools
import math

import numpy as np
import pytest

from services.evaluator import prompts
from services.evaluator.service import EvaluatorService
from services.fusion.decider import Decider
from services.render import overlay
from services.render.labels import OWN_CLEARANCE, Box, LabelRequest, Marker, place_labels
from services.render.legibility import read_view
from services.render.renderer import SceneMirror
from shared import tasks
from shared.cameras import Camera, load_views
from shared.config import PROJECT_ROOT
from shared.errors import AGError, ConfigError
from shared.imaging import encode_png
from shared.inset import OFFSETS, Inset, InsetSpec, inset_size, plan_insets, readable
from shared.messages import AssessRequest, DecideRequest, RenderRequest, Segment, ViewImage
from shared.settings.project import load_project_config
from shared.sim.bullet import pb

from .test_evaluator_openai import with_evaluators

W, H = 640, 480
PROMPTS = PROJECT_ROOT / "configs" / "prompts"
VIEWS = load_views()


def _segment(cid: int, start, end, n: int = 12) -> Segment:
    return Segment(id=cid, waypoints=np.linspace(start, end, n), orientations=np.tile([1.0, 0, 0, 0], (n, 1)))


def _first(*args, **kwargs) -> Inset | None:
    """The first inset a view would carry (the one that reads the most)."""
    planned = plan_insets(*args, **kwargs)
    return planned[0] if planned else None


def _fan(here: np.ndarray, count: int, length: float, first: int = 1) -> list[Segment]:
    """``count`` candidates from ``here``, ``length`` metres long, spread round the vertical (and a little down)."""
    out = []
    for k in range(count):
        angle = 2 * math.pi * k / count
        direction = np.array([math.cos(angle), math.sin(angle), -0.3])
        out.append(_segment(first + k, here, here + length * direction / np.linalg.norm(direction)))
    return out


def test_a_crop_is_the_same_camera_magnified_and_the_renderer_draws_it_there(sponge):
    mirror, _, state = sponge
    camera = mirror.camera(VIEWS[1], W, H)
    tcp = np.array(state.tcp.position)
    points = tcp + np.random.default_rng(0).normal(0.0, 0.02, (30, 3))
    pixels, depth = camera.project(points)
    cropped = camera.crop(pixels[0, 0] - 40, pixels[0, 1] - 30, 80, 256, 192)
    inside, cropped_depth = cropped.project(points)
    assert np.allclose((pixels - [pixels[0, 0] - 40, pixels[0, 1] - 30]) * 256 / 80, inside, atol=1e-9)
    assert np.allclose(depth, cropped_depth)  # the same eye and line of sight: the same depths
    assert cropped.focal_px == pytest.approx(camera.focal_px * 256 / 80)
    # PyBullet draws through the cropped projection: the TCP's own pixel shows the gripper at the TCP's depth.
    _, _, _, buffer, _ = pb.getCameraImage(
        256, 192, cropped.view_list, cropped.projection_list, renderer=pb.ER_TINY_RENDERER,
        physicsClientId=mirror.world.client,
    )  # fmt: skip
    centre, centre_depth = cropped.project(tcp[None, :])
    u, v = (int(c) for c in centre[0])
    drawn = cropped.depth_from_buffer(np.asarray(buffer, dtype=np.float32).reshape(192, 256))[v, u]
    full = camera.depth_from_buffer(_full_depth(mirror, camera))
    pu, pv = (int(c) for c in camera.project(tcp[None, :])[0][0])
    assert abs(drawn - full[pv, pu]) < 0.02  # the crop shows what the view shows at that pixel
    assert drawn < centre_depth[0] + 0.05


def _full_depth(mirror: SceneMirror, camera: Camera) -> np.ndarray:
    _, _, _, buffer, _ = pb.getCameraImage(
        camera.width, camera.height, camera.view_list, camera.projection_list, renderer=pb.ER_TINY_RENDERER,
        physicsClientId=mirror.world.client,
    )  # fmt: skip
    return np.asarray(buffer, dtype=np.float32).reshape(camera.height, camera.width)


def test_short_candidates_get_an_inset_that_makes_them_readable_and_long_ones_none(sponge):
    mirror, _, state = sponge
    camera = mirror.camera(VIEWS[1], W, H)  # the front view of the whole workspace
    tcp = np.array(state.tcp.position)
    spec = InsetSpec()
    short = {s.id: np.asarray(s.waypoints) for s in _fan(tcp, 6, 0.015)}
    assert not any(readable(camera, w, spec.min_path_px) for w in short.values())
    planned = _first(camera, short, tcp, spec)
    assert planned is not None and planned.zoom > 1
    assert set(planned.readable) == set(short)  # all six read at ≥ 48 px in the inset
    for waypoints in short.values():
        assert readable(planned.camera, waypoints, spec.min_path_px)
    w, h = inset_size(spec, W, H)
    x0, y0, x1, y1 = planned.box
    assert (x1 - x0, y1 - y0) == (w, h) and x0 >= 0 and x1 <= W and y0 >= 0 and y1 <= H
    sx0, sy0, sx1, sy1 = planned.source
    assert x1 <= sx0 or sx1 <= x0 or y1 <= sy0 or sy1 <= y0  # it never hides the region it magnifies
    # Candidates the view already draws long enough need no inset, and a disabled inset is never planned.
    sideways = [(0.15, 0, 0), (-0.15, 0, 0), (0.1, 0, -0.1), (-0.1, 0, -0.1)]  # across the front view
    long = {k + 1: np.linspace(tcp, tcp + np.array(d), 12) for k, d in enumerate(sideways)}
    assert all(readable(camera, w, spec.min_path_px) for w in long.values())
    assert _first(camera, long, tcp, spec) is None
    assert _first(camera, short, tcp, InsetSpec(enabled=False)) is None
    assert _first(camera, short, tcp, None) is None


def test_the_inset_picks_the_magnification_that_reads_the_most_and_the_corner_that_hides_least(sponge):
    mirror, _, state = sponge
    camera = mirror.camera(VIEWS[1], W, H)
    tcp = np.array(state.tcp.position)
    spec = InsetSpec()
    # Four 1 cm candidates and four of 4 cm: no single zoom reads both; the one that reads more wins.
    mixed = {s.id: np.asarray(s.waypoints) for s in _fan(tcp, 4, 0.01) + _fan(tcp, 4, 0.04, first=5)}
    planned = _first(camera, mixed, tcp, spec)
    assert planned is not None
    # Against the brute force through real cropped cameras: every zoom, the TCP centred or shifted toward where the
    # candidates go; the plan reads the most, and at the smallest zoom that does.
    counts = {}
    w, h = inset_size(spec, W, H)
    pixel = camera.project(tcp[None, :])[0][0]
    for zoom, (dx, dy) in itertools.product(spec.zooms, OFFSETS):
        x0 = pixel[0] - dx * w / zoom - w / zoom / 2
        y0 = pixel[1] - dy * h / zoom - h / zoom / 2
        crop = camera.crop(x0, y0, w / zoom, w, h)
        counts[zoom, dx, dy] = sum(readable(crop, p, spec.min_path_px) for p in mixed.values())
    most = max(counts.values())
    assert len(planned.readable) == most
    assert planned.zoom == min(z for (z, _, _), n in counts.items() if n == most)
    # Short and longer moves that all go one way (sideways, across the view): no centred crop reads both (the zoom
    # the 9 mm ones need puts the 2.4 cm ones' endpoints out of it); the inset shifts to hold them, the TCP off centre.
    ends = [(0.009, -0.002), (0.009, 0.0), (0.009, 0.002), (0.024, -0.005), (0.024, 0.0), (0.024, 0.005)]
    one_way = {k + 1: np.linspace(tcp, tcp + np.array([x, y, 0.0]), 12) for k, (x, y) in enumerate(ends)}
    shifted = _first(camera, one_way, tcp, spec)
    assert shifted is not None and set(shifted.readable) == set(one_way)
    centre = camera.project(tcp[None, :])[0][0]
    sx0, sy0, sx1, sy1 = shifted.source
    assert sx0 < centre[0] < sx1 and sy0 < centre[1] < sy1  # the gripper is in it
    assert abs((sx0 + sx1) / 2 - centre[0]) > 1.0  # but not in its middle: the crop went where the moves go
    # Points to avoid (the Set-of-Mark anchors) under the chosen corner move the inset to another corner.
    x0, y0, x1, y1 = planned.box
    crowd = np.array([[x, y] for x in np.linspace(x0 + 5, x1 - 5, 6) for y in np.linspace(y0 + 5, y1 - 5, 6)])
    moved = _first(camera, mixed, tcp, spec, avoid=crowd)
    assert moved is not None and moved.corner != planned.corner


def test_a_second_inset_reads_at_its_own_zoom_the_moves_the_first_leaves_unread(sponge):
    """One zoom reads one band of lengths: the 1 cm moves need a crop that cannot hold the 4 cm ones. With
    ``count = 2`` a second inset, planned for what the view and the first inset leave unread, reads the rest at
    another zoom, in another corner, and neither covers what either magnifies. The view draws both."""
    mirror, _, state = sponge
    camera = mirror.camera(VIEWS[1], W, H)
    tcp = np.array(state.tcp.position)
    mixed = {s.id: np.asarray(s.waypoints) for s in _fan(tcp, 4, 0.01) + _fan(tcp, 4, 0.04, first=5)}
    (alone,) = plan_insets(camera, mixed, tcp, InsetSpec(count=1))
    first, second = plan_insets(camera, mixed, tcp, InsetSpec(count=2))
    # The first inset is planned as a single one is.
    assert (first.zoom, first.source, first.box, first.readable) == (
        alone.zoom,
        alone.source,
        alone.box,
        alone.readable,
    )
    together = set(first.readable) | set(second.readable)
    assert len(together) > len(first.readable)
    # What neither reads, no crop of any zoom and offset reads (the brute force, through real cropped cameras).
    spec = InsetSpec()
    w, h = inset_size(spec, W, H)
    pixel = camera.project(tcp[None, :])[0][0]
    crops = [
        camera.crop(pixel[0] - (dx + 0.5) * w / z, pixel[1] - (dy + 0.5) * h / z, w / z, w, h)
        for z, (dx, dy) in itertools.product(spec.zooms, OFFSETS)
    ]
    for key in set(mixed) - together:
        assert not any(readable(crop, mixed[key], spec.min_path_px) for crop in crops)
    assert not set(first.readable) & set(second.readable) and first.zoom != second.zoom
    assert first.corner != second.corner
    for box in (first.box, second.box):
        for source in (first.source, second.source):
            x0, y0, x1, y1 = box
            sx0, sy0, sx1, sy1 = source
            assert x1 <= sx0 or sx1 <= x0 or y1 <= sy0 or sy1 <= y0  # no inset hides what an inset magnifies
    for inset in (first, second):
        assert all(readable(inset.camera, mixed[key], InsetSpec().min_path_px) for key in inset.readable)
    # Drawn: both pasted, each with its own render, and no label of the view under either.
    segments = _fan(tcp, 4, 0.01) + _fan(tcp, 4, 0.04, first=5)
    view = mirror.draw(VIEWS[1], W, H, segments, True, [], inset=InsetSpec(count=2))
    assert [p.zoom for p, _ in view.insets] == [first.zoom, second.zoom]
    for planned, detail in view.insets:
        x0, y0, x1, y1 = planned.box
        assert np.array_equal(view.image[y0 + 3 : y1 - 3, x0 + 3 : x1 - 3], detail.image[3:-3, 3:-3])
        assert all(not label.box.intersects(Box(*planned.box)) for label in view.drawn.labels)
    _, reading = read_view(mirror, VIEWS[1], W, H, segments, True, mirror.workspace, inset=InsetSpec(count=2))
    _, single = read_view(mirror, VIEWS[1], W, H, segments, True, mirror.workspace, inset=InsetSpec(count=1))
    assert reading.inset_zooms == (first.zoom, second.zoom) and reading.legible > single.legible


def test_bad_inset_settings_name_the_field():
    with pytest.raises(ConfigError, match="zooms"):
        load_project_config(None, ["render.inset.zooms=[0.5, 2.0]"])
    with pytest.raises(ConfigError, match="size"):
        load_project_config(None, ["render.inset.size=0.9"])
    config, _ = load_project_config(None, [])
    assert config.render.inset.enabled and config.render.inset.requested() is config.render.inset
    paper, _ = load_project_config("configs/paper.toml", [])
    assert not paper.render.inset.enabled and paper.render.inset.requested() is None  # the paper draws none
    request = RenderRequest(episode_id="e", version=1, views=[1], segments=[], inset=config.render.inset)
    assert RenderRequest.model_validate(request.model_dump()).inset == config.render.inset


def test_a_drawn_inset_is_pasted_framed_with_its_labels_and_the_views_labels_stay_out(sponge):
    mirror, _scene, state = sponge
    tcp = np.array(state.tcp.position)
    segments = _fan(tcp, 6, 0.015)
    spec = InsetSpec()
    plain = mirror.draw(VIEWS[1], W, H, segments, True, [])
    view = mirror.draw(VIEWS[1], W, H, segments, True, [], inset=spec)
    assert plain.insets == () and len(view.insets) == 1  # one zoom reads all six
    ((planned, detail),) = view.insets
    x0, y0, x1, y1 = planned.box
    assert np.array_equal(view.image[y0 + 3 : y1 - 3, x0 + 3 : x1 - 3], detail.image[3:-3, 3:-3])
    assert not np.array_equal(view.image[y0:y1, x0:x1], plain.image[y0:y1, x0:x1])
    outside = np.ones((H, W), dtype=bool)
    outside[y0:y1, x0:x1] = False
    box = Box(x0, y0, x1, y1)
    assert all(not label.box.intersects(box) for label in view.drawn.labels)  # no label of the view under it
    # In the inset every candidate ends inside and is labelled; the same draw gives the same pixels.
    assert {c.id for c in detail.drawn.candidates if c.label is not None} == {s.id for s in segments}
    again = mirror.draw(VIEWS[1], W, H, segments, True, [], inset=spec)
    assert np.array_equal(again.image, view.image)
    # The legibility reading counts what the inset makes readable, and says so.
    workspace = mirror.workspace
    _, plain_reading = read_view(mirror, VIEWS[1], W, H, segments, True, workspace)
    _, reading = read_view(mirror, VIEWS[1], W, H, segments, True, workspace, inset=spec)
    assert plain_reading.inset_zooms == () and reading.inset_zooms == (planned.zoom,)
    assert plain_reading.legible == 0  # 1.5 cm is ~10 px in the front view
    assert reading.legible > 0 and all(c.by_inset for c in reading.candidates if c.legible)
    assert reading.colliding_pairs == 0


def test_a_label_goes_ahead_of_its_path_and_never_on_its_own_line(sponge):
    mirror, _, state = sponge
    tcp = np.array(state.tcp.position)
    segments = _fan(tcp, 8, 0.12)  # long paths: each label has room beyond its endpoint
    view = mirror.draw(VIEWS[4], W, H, segments, False, [])
    camera = view.drawn.camera
    ahead = 0
    for candidate, segment in zip(view.drawn.candidates, segments, strict=True):
        label = candidate.label
        assert label is not None and label.clear
        pixels, depth = camera.project(np.asarray(segment.waypoints))
        line = pixels[depth > overlay.NEAR]
        dense = np.vstack([np.linspace(a, b, 20) for a, b in itertools.pairwise(line)])
        b = label.box
        assert not np.any(
            (dense[:, 0] >= b.x0 - 4)
            & (dense[:, 0] < b.x1 + 4)
            & (dense[:, 1] >= b.y0 - 4)
            & (dense[:, 1] < b.y1 + 4)
        ), f"T{candidate.id}'s label covers its own line"
        if candidate.endpoint_in_frame:
            heading = line[-1] - line[-2]
            centre = np.array([(b.x0 + b.x1) / 2, (b.y0 + b.y1) / 2]) - line[-1]
            ahead += float(centre @ heading) > math.cos(math.radians(45)) * np.linalg.norm(
                centre
            ) * np.linalg.norm(heading)
    in_frame = sum(c.endpoint_in_frame for c in view.drawn.candidates)
    assert (
        in_frame >= 4 and ahead >= in_frame - 1
    )  # outward: beyond the endpoint, within 45° of the path's heading


def test_a_label_is_never_placed_over_its_own_line_even_where_that_spot_is_nearest():
    # A line arriving from the left at an anchor and going on past it (a path that leaves the frame and comes back
    # in view would do this): the spots ahead and behind are its own line; the label goes beside it.
    anchor = Marker(200.0, 200.0, 8.0)
    line = np.array([[100.0, 200.0], [300.0, 200.0]])
    for direction in ((1.0, 0.0), None):
        (placed,) = place_labels([LabelRequest("T1", anchor, 30, 20, direction, line)], [], 640, 480)
        b = placed.box
        assert not (b.y0 - OWN_CLEARANCE <= 200 < b.y1 + OWN_CLEARANCE), f"{b} covers its own line"
        assert placed.clear


def _question(insets: int) -> AssessRequest:
    segment = Segment(
        id=1, waypoints=[[0.0, 0.0, 1.0], [0.0, 0.01, 1.0]], orientations=[[1.0, 0.0, 0.0, 0.0]] * 2
    )
    task = tasks.load_task("tape_stacking").context(1)
    return AssessRequest(
        episode_id="ep", step=2, version=3, kind="assess", task=task, segments=[segment], views=[1, 4],
        images=[b"png"], insets=insets,
    )  # fmt: skip


@pytest.mark.parametrize("kind", ["structured", "holistic", "pivot"])
def test_the_prompt_names_the_inset_only_when_the_views_carry_one_and_is_v3_without(kind):
    v3, v4 = (prompts.load_template(PROMPTS, f"{kind}-{v}", kind) for v in ("v3", "v4"))  # type: ignore[arg-type]
    assert v4.describes_inset and not v3.describes_inset
    plain, with_inset, with_two, old = (
        prompts.render(v4, _question(0)),
        prompts.render(v4, _question(1)),
        prompts.render(v4, _question(2)),
        prompts.render(v3, _question(0)),
    )
    assert plain.user == old.user and plain.system == old.system  # without an inset: v3 word for word
    assert 'captioned "detail xN"' in with_inset.user and "detail" not in plain.user
    assert prompts.INSET_TEXT.strip() in with_inset.user and "insets" not in with_inset.user
    # Up to two insets a view (the default [render.inset] count): the prompt says so, and that each has its own N.
    assert "up to two framed insets" in with_two.user and "each inset its own N" in with_two.user
    assert with_two.user.replace(prompts.inset_text(2), "") == plain.user


async def test_a_vlm_whose_templates_cannot_name_the_inset_refuses_to_start(hub, config, tmp_path):
    table = {
        "name": "vlm", "provider": "openai", "base_url": "http://127.0.0.1:9/v1", "model": "m",
        "cache": "off", "cache_dir": str(tmp_path / "cache"),
    }  # fmt: skip
    old = {
        **table,
        "templates": {"structured": "structured-v3", "holistic": "holistic-v3", "pivot": "pivot-v3"},
    }
    with pytest.raises(ConfigError, match=r"structured-v3\.toml has no \$inset"):
        EvaluatorService(hub, "vlm", with_evaluators(config, old))
    EvaluatorService(hub, "vlm", with_evaluators(config, table))  # the v4 defaults name it
    off = with_evaluators(config, old).model_copy(deep=True)
    off.render.inset = InsetSpec(enabled=False)
    EvaluatorService(hub, "vlm", off)  # v3 with no inset drawn: the paper preset's prompt


async def test_fusion_tells_the_evaluators_when_its_renders_carry_the_inset():
    asked: list[AssessRequest] = []

    async def render(request, views):
        return {
            v: ViewImage(view=v, png=encode_png(np.zeros((48, 64, 3), np.uint8)), width=64, height=48)
            for v in views
        }

    async def ask(name, request):
        asked.append(request)
        raise AGError("not answering: the question is what this test reads")

    config, _ = load_project_config(None, [])
    for insets in (2, 1, 0):
        asked.clear()
        decider = Decider(config.fusion, list(VIEWS), render, ask, insets=insets)
        segment = Segment(
            id=1, waypoints=[[0.0, 0.0, 1.0], [0.0, 0.01, 1.0]], orientations=[[1.0, 0, 0, 0]] * 2
        )
        request = DecideRequest(
            episode_id="ep", step=0, version=1, task=tasks.load_task("tape_stacking").context(0),
            segments=[segment], evaluators=["oracle"], active_views=[1, 4, 7],
        )  # fmt: skip
        with contextlib.suppress(AGError):
            await decider.decide(request)
        assert asked and all(q.insets == insets for q in asked)
