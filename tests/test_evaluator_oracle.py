"""The oracle evaluator (privileged simulator state, not a VLM): deterministic for a seed, perception noise that
grows as a view's geometric clarity falls (endpoint separation, occlusion of the target) and more for the holistic
prompt, and the injected latency."""

from __future__ import annotations

import numpy as np
import pytest

from services.evaluator.config import OracleEvaluatorConfig
from services.evaluator.oracle import DEFAULT_WEIGHTS, Oracle, target_occlusion
from services.evaluator.service import EvaluatorService
from services.twin.service import TwinService
from shared import keys, tasks
from shared.cameras import load_views
from shared.messages import AssessRequest, BodySpec, Pose, ResetRequest, Segment
from shared.sim import cell, ur5e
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


def residual_std(o: Oracle, scene, state, view: int, prompt: str = "structured", samples: int = 60) -> float:
    """Spread of perceived minus true scores over many request seeds (entries far from the 1/10 clip only)."""
    segments = fan(state)
    truth, _ = o.true_scores(TASK, scene, state, 0, segments)
    residuals: list[float] = []
    for seed in range(samples):
        reply = o.assess(request(state, [view], seed, prompt, segments), TASK, scene, state)
        for score in reply.views[0].scores:
            true = truth[score.id]
            if prompt == "holistic":
                true = np.full(4, float(DEFAULT_WEIGHTS @ true))
            keep = (true > 3.0) & (true < 8.0)
            residuals.extend(
                (score.as_vector() - true)[keep][:1]
                if prompt == "holistic"
                else (score.as_vector() - true)[keep]
            )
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
    assert first.template_version == "oracle-v3" and first.provider == "oracle"


def test_without_noise_the_oracle_answers_the_true_scores_in_every_view(world):
    scene, state = world
    o = oracle(noise=0.0)
    segments = fan(state)
    truth, _ = o.true_scores(TASK, scene, state, 0, segments)
    reply = o.assess(request(state, [1, 4, 7], segments=segments), TASK, scene, state)
    for view in reply.views:
        for score in view.scores:
            assert np.allclose(score.as_vector(), np.clip(np.round(truth[score.id], 1), 1, 10))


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


def test_perception_noise_falls_as_view_clarity_rises(world):
    scene, state = world
    o = oracle(noise=1.0)
    goal = tasks.stage_goal(TASK, 0, scene, state)
    segments = fan(state)
    clarity = {v: o.clarity(v, segments, goal, scene, state) for v in o.views}
    clearest, murkiest = max(clarity, key=clarity.get), min(clarity, key=clarity.get)
    assert clarity[clearest] - clarity[murkiest] > 1.0
    clear_std = residual_std(o, scene, state, clearest)
    murky_std = residual_std(o, scene, state, murkiest)
    assert murky_std > 1.1 * clear_std
    for view, std in ((clearest, clear_std), (murkiest, murky_std)):  # and it is the documented spread
        assert std == pytest.approx(o.spread(clarity[view], "structured"), rel=0.15)


def test_the_same_view_is_noisier_once_its_target_is_occluded(world):
    scene, state = world
    o = oracle(noise=1.0)
    open_std = residual_std(o, scene, state, TOP_VIEW)
    hidden_std = residual_std(o, with_wall(scene, state, TOP_VIEW), state, TOP_VIEW)
    assert hidden_std > 1.15 * open_std


def test_the_holistic_prompt_is_noisier_than_the_structured_one(world):
    scene, state = world
    o = oracle(noise=1.0)
    assert o.spread(5.0, "holistic") == pytest.approx(1.5 * o.spread(5.0, "structured"))
    structured = residual_std(o, scene, state, TOP_VIEW)
    holistic = residual_std(o, scene, state, TOP_VIEW, prompt="holistic", samples=150)
    assert holistic > 1.25 * structured
    reply = o.assess(request(state, [TOP_VIEW], prompt="holistic"), TASK, scene, state)
    assert all(len(set(s.as_vector())) == 1 for s in reply.views[0].scores)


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
