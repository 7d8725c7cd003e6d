"""The loop's rules between a decision and the next step (services/control/rules.py), as pure functions: the hold
rule, the transition gate and the retry prior, each at the project's setting and at the paper's."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.control import rules
from services.control.progress import Progress
from services.control.records import CandidateRecord, StepRecord
from shared.messages import CandidateScore, DecideReply, Segment, Signals, ValidateReply
from shared.scene import Pose, TwinState
from shared.settings.control import PlannerConfig

ORIGIN = np.zeros(3)
STATE = TwinState(
    episode_id="ep", scene_id="s", version=1, joints=[0.0] * 6, tcp=Pose(position=(0, 0, 0)), gripper_closed=False,
    bodies=[],
)  # fmt: skip


def decision(alignment: float, signals: Signals | None = None) -> DecideReply:
    criteria = (8.0, alignment, 6.0, 8.0)
    return DecideReply(
        chosen=1,
        scores=[CandidateScore(id=1, score=6.0, criteria=criteria), CandidateScore(id=2, score=5.0)],
        views=[],
        active_views=[1, 2, 3],
        signals=signals or Signals(),
        evaluators=[],
    )


def validation(grasped: str | None = None, released: str | None = None) -> ValidateReply:
    return ValidateReply(ok=True, reason="", state=STATE, grasped=grasped, released=released, elapsed_ms=1.0)


def segment(id: int, end: tuple[float, float, float]) -> Segment:
    waypoints = np.array([ORIGIN, end])
    return Segment(id=id, waypoints=waypoints, orientations=np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)))


def step(*dropped: tuple[float, float, float]) -> StepRecord:
    candidates = [
        CandidateRecord(id=10 + i, target=t, status="dropped", reason="ik") for i, t in enumerate(dropped)
    ]
    return StepRecord(
        index=0, stage=0, stage_name="s", stage_step=0, count=8, radius=0.1, theta_deg=30, version=1,
        candidates=candidates,
    )  # fmt: skip


def test_a_best_candidate_that_does_not_advance_the_stage_is_held_until_max_holds() -> None:
    planner = PlannerConfig()  # hold_alignment 4, max_holds 3
    reason = rules.hold_reason(planner, "full", decision(alignment=3.2), holds=0)
    assert reason is not None and reason.startswith("held: the best candidate T1 has task alignment 3.2 < 4")
    assert rules.hold_reason(planner, "full", decision(alignment=3.2), holds=planner.max_holds) is None
    assert rules.hold_reason(planner, "full", decision(alignment=4.5), holds=0) is None
    assert (
        rules.hold_reason(planner, "pivot", decision(alignment=3.2), holds=0) is None
    )  # picks, not criteria


@pytest.mark.parametrize(
    "signals",
    [Signals(gripper="close"), Signals(stage_transition=True), Signals(task_complete=True)],
    ids=["gripper", "transition", "complete"],
)
def test_a_step_whose_signals_act_there_proceeds_whatever_its_alignment(signals: Signals) -> None:
    assert (
        rules.hold_reason(PlannerConfig(), "full", decision(alignment=2.0, signals=signals), holds=0) is None
    )


def test_the_papers_setting_never_holds() -> None:
    assert (
        rules.hold_reason(PlannerConfig(hold_alignment=0.0), "full", decision(alignment=1.0), holds=0) is None
    )


@pytest.mark.parametrize(
    ("gripper", "grasped", "released", "gated"),
    [("close", None, None, False), ("close", "sponge", None, True), ("open", None, None, False),
     ("open", None, "sponge", True), ("none", None, None, True)],
)  # fmt: skip
def test_a_transition_signalled_with_a_gripper_action_that_did_not_happen_is_gated(
    gripper: str, grasped: str | None, released: str | None, gated: bool
) -> None:
    signals = Signals(gripper=gripper, stage_transition=True, task_complete=False)
    reply, checked = decision(alignment=8.0, signals=signals), validation(grasped, released)
    outcome = rules.moved(PlannerConfig(), checked, reply, None)
    assert outcome.kind == "moved" and outcome.state is STATE and outcome.transition is gated
    assert rules.moved(
        PlannerConfig(transition_gate=False), checked, reply, None
    ).transition  # the paper's text


def test_a_rejected_candidate_turns_the_retry_prior_away_only_with_the_penalty() -> None:
    """Two candidates scored alike, +x and +y: with the penalty the rejected +x direction pushes the axis off it."""
    planner = PlannerConfig(infeasible_penalty=False)
    segments = [segment(1, (0.1, 0.0, 0.0)), segment(2, (0.0, 0.1, 0.0))]
    scores = {1: 7.0, 2: 6.9}
    kept = rules.retry_prior(planner, step(), ORIGIN, segments, scores, segments[0], penalise=False)
    turned = rules.retry_prior(planner, step(), ORIGIN, segments, scores, segments[0], penalise=True)
    assert kept is not None and turned is not None
    assert kept.axis[0] > kept.axis[1]  # the best (+x, 7.0) leads
    assert turned.axis[1] > 0.9  # +x now scores below +y: the axis is the feasible +y, turned from +x


def test_proposals_the_filter_dropped_push_the_next_prior_away_with_infeasible_penalty() -> None:
    segments = [segment(1, (0.1, 0.0, 0.0)), segment(2, (0.0, 0.1, 0.0))]
    scores = {1: 7.0, 2: 6.0}
    blocked = step((0.1, -0.1, 0.0), (0.1, -0.05, 0.0))  # a wall toward -y
    plain = rules.next_prior(PlannerConfig(infeasible_penalty=False), blocked, ORIGIN, segments, scores)
    penalised = rules.next_prior(PlannerConfig(), blocked, ORIGIN, segments, scores)
    assert plain is not None and penalised is not None
    assert penalised.axis[1] > plain.axis[1]  # turned further from the dropped directions


@pytest.mark.parametrize("reset", [True, False], ids=["project", "paper"])
def test_a_barren_step_leaves_no_guidance_and_the_project_restarts_the_stage_with_its_trust_region(
    reset,
) -> None:
    planner = PlannerConfig(barren_reset=reset)
    prior = rules.next_prior(planner, step(), ORIGIN, [segment(1, (0.1, 0.0, 0.0))], {1: 5.0})
    progress = Progress(state=STATE, stage_step=7, holds=2, trust=0.034, prior=prior, barren=1)
    rules.after_barren(planner, progress)
    assert progress.prior is None and progress.holds == 0 and progress.barren == 2
    if reset:  # the stage's initial N, R and θ: the shrunk radius of the held steps does not survive
        assert progress.stage_step == 0 and progress.trust == math.inf
    else:  # the paper's reading: a step of the stage like any other
        assert progress.stage_step == 8 and progress.trust == 0.034
