"""The oracle evaluator (privileged simulator state, not a VLM): deterministic for a seed, perception noise that
follows each view's geometry per criterion (occlusion of the target, the path out of frame, end-on or hidden,
neighbours confused), the same whatever the prompt or variant asks, and the injected latency."""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest

from services.evaluator.oracle import DEFAULT_WEIGHTS, Oracle
from services.evaluator.perception import (
    FACTORS,
    RAY_STEP,
    Occluders,
    arm_capsules,
    distances,
    smooth_normals,
    spreads,
    target_occlusion,
    view_geometry,
)
from services.evaluator.service import EvaluatorService
from services.fusion.fuse import fuse
from services.twin.service import TwinService
from shared import framing, keys, tasks
from shared.cameras import Camera, load_views
from shared.inset import READABLE_PATH_PX, InsetSpec, drawn_length
from shared.messages import AssessRequest, BodySpec, Pose, ResetRequest, Segment
from shared.settings.evaluator import OracleEvaluatorConfig, PerceptionModel
from shared.sim import cell, ur5e
from shared.sim.shapes import signed_distance, signed_distances
from shared.sim.world import World
from tests.conftest import make_config

TASK = tasks.load_task("sponge_stacking")
TOP_VIEW = 5
SIDE_VIEW = 3


@pytest.fixture(scope="module")
def world():
    scene = TASK.reset(0)
    sim = World(scene, gravity=False)
    try:
        yield scene, sim.snapshot("ep", 1)
    finally:
        sim.close()


def oracle(noise: float = 1.0, seed: int = 0) -> Oracle:
    spec = OracleEvaluatorConfig(name="o", provider="oracle", noise=noise, seed=seed)
    return Oracle(spec, load_views(), 320, 240)


def fan(state, count: int = 8) -> list[Segment]:
    """Candidates fanned out around the TCP, descending a little."""
    here = np.array(state.tcp.position)
    out = []
    for k in range(count):
        angle = 2 * np.pi * k / count
        target = here + 0.15 * np.array([np.cos(angle), np.sin(angle), -0.5])
        out.append(
            Segment(
                id=k + 1,
                waypoints=np.linspace(here, target, 6),
                orientations=np.tile(state.tcp.orientation, (6, 1)),
            )
        )
    return out


def request(state, views, seed=0, prompt="structured", segments=None) -> AssessRequest:
    return AssessRequest(
        episode_id="ep",
        step=3,
        version=state.version,
        kind="view" if len(views) == 1 else "assess",
        prompt=prompt,
        task=TASK.context(0),
        segments=segments or fan(state),
        views=list(views),
        images=[b"\x89PNG\r\n\x1a\n"],
        seed=seed,
    )


def residual_std(o: Oracle, scene, state, view: int, samples: int = 60) -> float:
    """Spread of perceived minus true scores over many request seeds (entries far from the 1/10 clip only)."""
    segments = fan(state)
    truth, _ = o.true_scores(TASK, scene, state, 0, segments)
    residuals: list[float] = []
    for seed in range(samples):
        reply = o.assess(request(state, [view], seed, segments=segments), TASK, scene, state)
        for score in reply.views[0].scores:
            true = truth[score.id]
            keep = (true > 3.0) & (true < 8.0)
            residuals.extend((score.as_vector() - true)[keep])
    assert len(residuals) > 100
    return float(np.std(residuals))


def with_wall(scene, state, view: int):
    """The scene with a plate halfway between ``view``'s camera and the grasp target, high above the paths."""
    eye = np.array(load_views()[view].eye)
    target = np.array(state.body("yellow_sponge").position)
    wall = BodySpec(
        name="wall", shape="box", size=[0.3, 0.3, 0.02], pose=Pose(position=tuple((eye + target) / 2))
    )
    return scene.model_copy(update={"bodies": [*scene.bodies, wall]})


# ------------------------------------------------------------------------------------------------ tests
def test_the_same_seed_gives_the_same_answer_and_another_seed_another(world):
    scene, state = world
    first = oracle(seed=3).assess(request(state, [1, 4, 7]), TASK, scene, state)
    again = oracle(seed=3).assess(request(state, [1, 4, 7]), TASK, scene, state)
    other = oracle(seed=4).assess(request(state, [1, 4, 7]), TASK, scene, state)
    assert first.views == again.views and first.signals == again.signals
    assert first.views != other.views
    assert first.template_version == "oracle-v6" and first.provider == "oracle"


def test_without_noise_the_oracle_answers_the_true_scores_in_every_view(world):
    scene, state = world
    o = oracle(noise=0.0)
    segments = fan(state)
    truth, _ = o.true_scores(TASK, scene, state, 0, segments)
    reply = o.assess(request(state, [1, 4, 7], segments=segments), TASK, scene, state)
    for view in reply.views:
        for score in view.scores:
            assert np.array_equal(score.as_vector(), np.clip(np.rint(truth[score.id]), 1, 10))


def test_every_answer_is_one_the_protocol_allows(world):
    """Integer criterion scores 1-10 and an integer clarity 0-10, at any noise (rounded after perception)."""
    scene, state = world
    for noise in (0.0, 0.5, 3.0):
        for prompt in ("structured", "holistic"):
            reply = oracle(noise=noise).assess(request(state, [1, 4, 7], prompt=prompt), TASK, scene, state)
            for view in reply.views:
                assert view.clarity == int(view.clarity) and 0 <= view.clarity <= 10
                for score in view.scores:
                    vector = score.as_vector()
                    assert (
                        np.array_equal(vector, np.rint(vector)) and vector.min() >= 1 and vector.max() <= 10
                    )


def test_temperature_0_the_same_view_of_the_same_scene_gets_the_same_answer_at_any_step(world):
    scene, state = world
    o = oracle(noise=1.0)  # correlation_m 0.02, fresh 0: the defaults
    at_step_3 = o.assess(request(state, [1, 4, 7]), TASK, scene, state)
    at_step_9 = o.assess(request(state, [1, 4, 7]).model_copy(update={"step": 9}), TASK, scene, state)
    assert at_step_3.views == at_step_9.views
    # Fresh draws (correlation 0, the model before issue 26, or a fresh share) answer anew at every step.
    for update in ({"correlation_m": 0.0}, {"fresh": 0.5}):
        spec = OracleEvaluatorConfig(name="o", provider="oracle", noise=1.0).model_copy(update=update)
        sampled = Oracle(spec, load_views(), 320, 240)
        first = sampled.assess(request(state, [1, 4, 7]), TASK, scene, state)
        again = sampled.assess(request(state, [1, 4, 7]), TASK, scene, state)
        later = sampled.assess(request(state, [1, 4, 7]).model_copy(update={"step": 9}), TASK, scene, state)
        assert first.views == again.views and first.views != later.views


def test_the_smooth_field_is_standard_normal_with_the_stated_correlation():
    length = 0.02
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.3, 0.3, (400, 3))
    values = smooth_normals("marginal", points, length, 4)
    assert abs(values.mean()) < 0.15 and values.std() == pytest.approx(1.0, abs=0.15)
    for distance, expected in ((0.005, math.exp(-(0.25**2) / 2)), (0.02, math.exp(-0.5)), (0.08, 0.0)):
        pairs = []
        for k in range(300):  # one field per key: the correlation over fields at one separation
            here = rng.uniform(-0.3, 0.3, 3)
            there = here + distance * np.array([1.0, 0.0, 0.0])
            pairs.append(smooth_normals(f"pair{k}", np.array([here, there]), length, 1)[:, 0])
        a, b = np.array(pairs).T
        assert float(np.corrcoef(a, b)[0, 1]) == pytest.approx(expected, abs=0.12), distance


def test_scenes_closer_than_the_correlation_length_get_correlated_answers(world):
    """Candidates whose endpoints moved 5 mm are answered with nearly the same errors; 10 cm, with unrelated ones."""
    scene, state = world
    o = oracle(noise=2.0)
    segments = fan(state)
    truth, _ = o.true_scores(TASK, scene, state, 0, segments)

    def moved(by: np.ndarray) -> list[Segment]:
        return [s.model_copy(update={"waypoints": s.waypoints + by}) for s in segments]

    def errors(reply, true) -> np.ndarray:
        return np.array([s.as_vector() - true[s.id] for s in reply.views[0].scores]).ravel()

    correlation = {}
    for shift in (0.005, 0.10):
        shifted = moved(np.array([shift, 0.0, 0.0]))
        truth_shifted, _ = o.true_scores(TASK, scene, state, 0, shifted)
        a, b = [], []
        for seed in range(40):  # another episode: other fields
            a.append(
                errors(o.assess(request(state, [1], seed, segments=segments), TASK, scene, state), truth)
            )
            reply = o.assess(request(state, [1], seed, segments=shifted), TASK, scene, state)
            b.append(errors(reply, truth_shifted))
        correlation[shift] = float(np.corrcoef(np.concatenate(a), np.concatenate(b))[0, 1])
    assert correlation[0.005] > 0.7 and abs(correlation[0.10]) < 0.3, correlation


def test_the_assessment_carries_the_oracles_truth_for_analysis_and_fusion_ignores_it(world):
    scene, state = world
    o = oracle(noise=1.0)
    segments = fan(state)
    truth, _ = o.true_scores(TASK, scene, state, 0, segments)
    reply = o.assess(request(state, [1, 4, 7], segments=segments), TASK, scene, state)
    assert {t.id: tuple(t.as_vector()) for t in reply.truth} == {
        cid: tuple(np.clip(v, 1, 10)) for cid, v in truth.items()
    }
    assert (
        o.assess(request(state, [4], segments=segments), TASK, scene, state).truth == []
    )  # a ranking question
    ids = [s.id for s in segments]
    fused = [
        fuse(ids, [1, 4, 7], {"o": r}, asked=["o"], weights=DEFAULT_WEIGHTS, lambda_c=0.5, prompt="structured",
             quorum=1)
        for r in (reply, reply.model_copy(update={"truth": []}))
    ]  # fmt: skip
    assert fused[0] == fused[1]


def test_occluding_the_target_lowers_clarity(world):
    scene, state = world
    o = oracle()
    goal = tasks.stage_goal(TASK, 0, scene, state)
    walled = with_wall(scene, state, TOP_VIEW)
    eye = np.array(load_views()[TOP_VIEW].eye)
    assert target_occlusion(eye, scene, state, "yellow_sponge") == 0.0
    assert target_occlusion(eye, walled, state, "yellow_sponge") == 1.0
    clear = o.view_clarity(TOP_VIEW, fan(state), goal, scene, state)
    hidden = o.view_clarity(TOP_VIEW, fan(state), goal, walled, state)
    assert hidden.occlusion == 1.0 and hidden.q < clear.q - 1.5
    # The plate hides nothing from the side.
    assert o.view_clarity(SIDE_VIEW, fan(state), goal, walled, state).occlusion == 0.0


def test_the_arm_itself_occludes_the_target_below_the_gripper(world):
    scene, state = world
    kin = ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
    above = np.array(state.body("yellow_sponge").position) + np.array([0.0, 0.0, 0.08])
    joints = kin.ik(above, np.array(state.tcp.orientation), np.array(state.joints))
    assert joints is not None
    hovering = state.model_copy(update={"joints": [float(q) for q in joints]})
    views = load_views()
    assert target_occlusion(np.array(views[TOP_VIEW].eye), scene, hovering, "yellow_sponge") >= 0.6
    assert target_occlusion(np.array(views[SIDE_VIEW].eye), scene, hovering, "yellow_sponge") == 0.0


def test_perception_noise_follows_each_views_geometry(world):
    scene, state = world
    o = oracle(noise=1.0)
    goal = tasks.stage_goal(TASK, 0, scene, state)
    segments = fan(state)
    spread = {
        v: float(spreads(o.config, o.geometry(v, segments, goal, scene, state)).mean()) for v in o.views
    }
    clearest, murkiest = min(spread, key=spread.get), max(spread, key=spread.get)
    assert spread[murkiest] > 1.2 * spread[clearest]
    clear_std = residual_std(o, scene, state, clearest)
    murky_std = residual_std(o, scene, state, murkiest)
    assert murky_std > 1.1 * clear_std
    for view, std in ((clearest, clear_std), (murkiest, murky_std)):  # and it is the documented spread
        assert std == pytest.approx(spread[view], rel=0.2)


def test_an_occluded_target_raises_target_hidden_and_the_alignment_noise_most(world):
    scene, state = world
    o = oracle(noise=1.0)
    goal = tasks.stage_goal(TASK, 0, scene, state)
    walled = with_wall(scene, state, TOP_VIEW)
    open_view = o.geometry(TOP_VIEW, fan(state), goal, scene, state)
    hidden_view = o.geometry(TOP_VIEW, fan(state), goal, walled, state)
    assert open_view.target_hidden == 0.0 and hidden_view.target_hidden == 1.0
    growth = spreads(o.config, hidden_view).mean(axis=0) - spreads(o.config, open_view).mean(axis=0)
    # Task alignment is judged by where the target is: its noise grows the most (by its sensitivity).
    assert int(np.argmax(growth)) == 1
    # At least by its sensitivity to the hidden target (the plate may hide parts of the paths too).
    assert growth[1] >= o.config.perception.alignment.target_hidden * o.config.noise - 1e-9


def test_a_path_seen_end_on_is_foreshortened_and_its_efficiency_noisier(world):
    scene, state = world
    o = oracle(noise=1.0)
    goal = tasks.stage_goal(TASK, 0, scene, state)
    eye = np.array(load_views()[TOP_VIEW].eye)
    here = np.array(state.tcp.position)
    toward = here + 0.12 * (eye - here) / np.linalg.norm(eye - here)
    sideways = here + np.array([0.12, 0.0, 0.0])
    segments = [
        Segment(
            id=i + 1, waypoints=np.linspace(here, end, 6), orientations=np.tile(state.tcp.orientation, (6, 1))
        )
        for i, end in enumerate((toward, sideways))
    ]
    geometry = o.geometry(TOP_VIEW, segments, goal, scene, state)
    assert geometry.foreshortening[0] > 0.9 and geometry.foreshortening[1] < 0.2
    sigma = spreads(o.config, geometry)
    assert sigma[0, 2] > sigma[1, 2] + 1.5  # efficiency: sensitivity 2 per unit of foreshortening


def _straight(state, ends) -> list[Segment]:
    here = np.array(state.tcp.position)
    return [
        Segment(
            id=i + 1, waypoints=np.linspace(here, end, 6), orientations=np.tile(state.tcp.orientation, (6, 1))
        )
        for i, end in enumerate(ends)
    ]


def test_a_candidate_drawn_shorter_than_a_reader_needs_is_perceived_with_more_noise(world):
    """Issue 32 §3: the same sideways move, 1 cm and 12 cm long, in the front view (framed on the workspace, as the
    farm draws it): the short one is drawn under 48 px, its short_path factor is 1 - drawn / 48 and each criterion's
    noise grows by its sensitivity times that; the long one has none. The detail inset, when the farm draws one,
    draws the short one longer and the factor shrinks with it; the factor reads no variant and no prompt."""
    scene, state = world
    here = np.array(state.tcp.position)
    segments = _straight(state, (here + [0.01, 0.0, 0.0], here + [0.12, 0.0, 0.0]))
    goal = tasks.stage_goal(TASK, 0, scene, state)
    spec = OracleEvaluatorConfig(name="o", provider="oracle", noise=1.0)
    plain = Oracle(spec, load_views(), 640, 480)
    geometry = plain.geometry(1, segments, goal, scene, state)
    assert geometry.drawn_px[0] < READABLE_PATH_PX <= geometry.drawn_px[1]
    assert geometry.short_path[0] == pytest.approx(1.0 - geometry.drawn_px[0] / READABLE_PATH_PX)
    assert geometry.short_path[1] == 0.0 and geometry.inset_zooms == ()
    blind = spec.model_copy(
        update={
            "perception": PerceptionModel.model_validate(
                {
                    k: {**v, "short_path": 0.0} if isinstance(v, dict) else v
                    for k, v in PerceptionModel().model_dump().items()
                }
            )
        }
    )
    growth = spreads(spec, geometry) - spreads(blind, geometry)
    g = [
        getattr(spec.perception, c).short_path for c in ("safety", "alignment", "efficiency", "plausibility")
    ]
    assert np.allclose(growth[0], np.array(g) * geometry.short_path[0]) and np.allclose(growth[1], 0.0)
    assert growth[0, 2] == growth[0].max() > 0  # efficiency, judged from the path's length and direction
    # The farm's camera, not the view as written: the front view framed on this scene's workspace.
    framed = framing.frame(load_views()[1], framing.scene_workspace(scene), None, 640, 480)
    assert geometry.drawn_px[1] == pytest.approx(
        drawn_length(Camera(framed, 640, 480), segments[1].waypoints)[0]
    )
    # With the inset the 1 cm move is drawn magnified: a smaller factor, less noise.
    inset = Oracle(spec, load_views(), 640, 480, InsetSpec())
    magnified = inset.geometry(1, segments, goal, scene, state)
    assert magnified.inset_zooms and magnified.drawn_px[0] > geometry.drawn_px[0]
    assert magnified.short_path[0] < geometry.short_path[0]
    assert spreads(spec, magnified)[0, 2] < spreads(spec, geometry)[0, 2]
    # Nothing the factor reads names a variant or a prompt: the geometry takes none, and every prompt of the same
    # question is answered from the same geometry.
    assert not {"variant", "prompt", "request"} & set(inspect.signature(view_geometry).parameters)
    assert not {"variant", "prompt", "request"} & set(inspect.signature(inset.geometry).parameters)


def test_neighbours_that_project_onto_each_other_are_partly_seen_as_each_other(world):
    scene, state = world
    here = np.array(state.tcp.position)
    far = here + np.array([0.0, 0.0, -0.12])
    near = far + np.array([0.002, 0.0, 0.0])
    other = here + np.array([0.15, 0.0, -0.05])
    segments = [
        Segment(
            id=i + 1, waypoints=np.linspace(here, end, 6), orientations=np.tile(state.tcp.orientation, (6, 1))
        )
        for i, end in enumerate((far, near, other))
    ]
    quiet = PerceptionModel().model_copy(update={"confusion_px": 12.0})
    o = Oracle(
        OracleEvaluatorConfig(name="o", provider="oracle", noise=1e-6, perception=quiet),
        load_views(),
        320,
        240,
    )
    goal = tasks.stage_goal(TASK, 0, scene, state)
    truth, _ = o.true_scores(TASK, scene, state, 0, segments)
    reply = o.assess(request(state, [TOP_VIEW], segments=segments), TASK, scene, state)
    seen = {s.id: s.as_vector() for s in reply.views[0].scores}
    geometry = o.geometry(TOP_VIEW, segments, goal, scene, state)
    assert geometry.separation_px[0] < 3.0 and geometry.separation_px[2] > 30.0
    mixed = 0.5 * np.exp(-geometry.separation_px[0] / 12.0)
    expected = (1 - mixed) * truth[1] + mixed * truth[2]
    assert np.array_equal(seen[1], np.clip(np.rint(expected), 1, 10))
    assert np.array_equal(seen[3], np.clip(np.rint(truth[3]), 1, 10))  # the lone one is seen as it is


def test_no_perception_parameter_depends_on_the_variant_or_the_prompt(world):
    scene, state = world
    names = {"full", "svt", "mvecw", "vgtg", "rcrm", "pivot", "holistic", "structured"}
    fields = set(OracleEvaluatorConfig.model_fields) | set(PerceptionModel.model_fields)
    assert not any(name in field for field in fields for name in names)
    assert "holistic_factor" not in OracleEvaluatorConfig.model_fields
    assert FACTORS == ("target_hidden", "out_of_frame", "foreshortening", "hidden_path", "short_path")
    # The same question in the holistic and the structured form sees the same: the holistic score is the
    # weighted sum of the criteria the structured answer reports, draw for draw.
    o = oracle(noise=1.0)
    structured = o.assess(request(state, [TOP_VIEW]), TASK, scene, state)
    holistic = o.assess(request(state, [TOP_VIEW], prompt="holistic"), TASK, scene, state)
    for s, h in zip(structured.views[0].scores, holistic.views[0].scores, strict=True):
        assert len(set(h.as_vector())) == 1
        # Both are rounded to integers after perception: they differ by the rounding of each criterion at most.
        assert h.safety == pytest.approx(float(np.clip(DEFAULT_WEIGHTS @ s.as_vector(), 1, 10)), abs=1.0)


async def test_the_injected_latency_delays_every_answer(
    start_service, client_bus, tmp_path, endpoint, secret
):
    project = make_config(
        tmp_path, endpoint, 'evaluators=[{name = "slow", provider = "oracle", latency_s = 0.4, noise = 0.5}]'
    )
    await start_service(TwinService, "main", project)
    await start_service(EvaluatorService, "slow", project)
    reset = await client_bus.request(
        keys.TWIN_RESET.key("c0", "main"),
        keys.TWIN_RESET,
        ResetRequest(episode_id="ep1", task="sponge_stacking", seed=0),
        20.0,
    )
    question = request(reset.state, [1, 4, 7]).model_copy(update={"episode_id": "ep1"})
    reply = await client_bus.request(keys.EVAL_ASSESS.key("c0", "slow"), keys.EVAL_ASSESS, question, 20.0)
    assert reply.latency_ms >= 400 and reply.usage.calls == 1
    assert all(v.valid for v in reply.views)


def _brute_hidden(eye, points, scene, state, exclude):
    """Every ray sample against every solid: what ``Occluders.hidden`` culls by bounding spheres."""
    lengths = np.linalg.norm(points - eye, axis=1)
    count = max(2, int(float(lengths.max()) / RAY_STEP))
    stop = np.maximum(0.0, 1.0 - 0.015 / np.maximum(lengths, 1e-6))
    t = np.linspace(0.0, 1.0, count)[None, :] * stop[:, None]
    flat = (eye + t[:, :, None] * (points - eye)[:, None, :]).reshape(-1, 3)
    blocked = np.zeros(len(flat), dtype=bool)
    for body in scene.bodies:
        if body.name not in exclude:
            blocked |= distances(body, *tasks.body_pose(scene, state, body.name), flat) < 0.0
    for a, b, radius in arm_capsules(state.joints):
        ab = b - a
        along = np.clip(((flat - a) @ ab) / float(ab @ ab), 0.0, 1.0)
        blocked |= np.linalg.norm(flat - (a + along[:, None] * ab), axis=1) < radius
    return blocked.reshape(len(points), count).any(axis=1)


@pytest.mark.parametrize("name", tasks.task_names())
def test_culled_occlusion_and_batched_distances_answer_as_the_brute_force(name):
    """The oracle's speed-ups change no answer: occlusion tested only inside bounding spheres equals every sample
    against every solid, and the batched signed distances equal the one-point ones, for every body of every task,
    with lines of sight from every view through the bodies and the arm."""
    task = tasks.load_task(name)
    scene = task.reset(1)
    sim = World(scene, gravity=False)
    try:
        state = sim.snapshot("ep", 1)
    finally:
        sim.close()
    rng = np.random.default_rng(7)
    centres = np.array([tasks.body_pose(scene, state, b.name)[0] for b in scene.bodies if b.name != "table"])
    points = np.concatenate(
        [centres + rng.normal(0.0, 0.03, centres.shape) for _ in range(4)] + [np.array([state.tcp.position])]
    )
    occluders = Occluders.of(scene, state)
    for view in load_views().values():
        eye = np.array(view.eye)
        for exclude in (set(), {scene.bodies[-1].name}):
            expected = _brute_hidden(eye, points, scene, state, exclude)
            assert np.array_equal(occluders.hidden(eye, points, exclude), expected)
    assert any(
        _brute_hidden(np.array(v.eye), points, scene, state, set()).any() for v in load_views().values()
    )  # some line of sight is blocked: the comparison is not between two empty answers
    for body in scene.bodies:
        position, orientation = tasks.body_pose(scene, state, body.name)
        one_by_one = [signed_distance(body, position, orientation, p) for p in points]
        assert np.allclose(
            signed_distances(body, position, orientation, points), one_by_one, rtol=0, atol=1e-12
        )
