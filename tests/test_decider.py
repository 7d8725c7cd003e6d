"""The decision step's logic with scripted evaluators: invalid answers, zero clarity, quorum, replacement, calls.

The Decider takes its collaborators (render some views, ask one evaluator) as async callables; here they are small
scripted functions in place of the render farm and the VLMs, so every edge case can be set up exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.cli.bench.latency import serialized
from services.fusion.decider import Decider
from services.fusion.fuse import fuse
from services.fusion.speculation import likely_sets
from shared.errors import RequestTimeout
from shared.imaging import encode_png
from shared.messages import (
    AssessReply,
    AssessRequest,
    CandidateScores,
    DecideRequest,
    OrientationRelation,
    Segment,
    Signals,
    StageInfo,
    TaskContext,
    ViewAssessment,
    ViewImage,
)
from shared.settings.fusion import FusionConfig

VIEWS = list(range(1, 9))
PNG = encode_png(np.zeros((24, 32, 3), dtype=np.uint8))
SEGMENTS = [
    Segment(
        id=i,
        waypoints=np.array([[0, 0, 0.9], [0.01 * i, 0, 0.9]]),
        orientations=np.tile([1.0, 0, 0, 0], (2, 1)),
    )
    for i in (1, 2, 3)
]
REQUEST = DecideRequest(
    episode_id="e",
    step=0,
    version=1,
    task=TaskContext(task="t", instruction="i", stage=StageInfo(index=0, count=1, name="s", description="d")),
    segments=SEGMENTS,
    evaluators=["a", "b"],
)


async def render(request: DecideRequest, views: list[int]) -> dict[int, ViewImage]:
    return {v: ViewImage(view=v, png=PNG, width=32, height=24) for v in views}


def scores(value_by_id: dict[int, float]) -> list[CandidateScores]:
    return [
        CandidateScores(id=i, safety=v, alignment=v, efficiency=v, plausibility=v)
        for i, v in value_by_id.items()
    ]


class Scripted:
    """Evaluators whose per-view answers are given: view -> (scores by id, clarity); None answers invalidly."""

    def __init__(
        self,
        answers: dict[str, dict[int, tuple[dict[int, float], float] | None]],
        broken: set[str] = frozenset(),
    ):
        self.answers = answers
        self.broken = broken
        self.calls: list[tuple[str, str, tuple[int, ...]]] = []

    async def __call__(self, name: str, request: AssessRequest) -> AssessReply:
        self.calls.append((name, request.kind, tuple(request.views)))
        if name in self.broken:
            raise RequestTimeout(f"{name}: no reply before the deadline")
        views = []
        for view in request.views:
            answer = self.answers[name].get(view)
            if answer is None:
                views.append(ViewAssessment(view=view, valid=False, reason="unparseable"))
            else:
                by_id, clarity = answer
                views.append(ViewAssessment(view=view, valid=True, clarity=clarity, scores=scores(by_id)))
        return AssessReply(
            evaluator=name,
            provider="scripted",
            kind=request.kind,
            views=views,
            signals=Signals(gripper="close"),
            latency_ms=0.0,
            template_version="test",
        )


def uniform(value_by_id: dict[int, float], clarity: float = 5.0) -> dict[int, tuple[dict[int, float], float]]:
    return {v: (value_by_id, clarity) for v in VIEWS}


async def test_a_view_whose_answers_are_all_invalid_is_left_out_of_fusion():
    a = uniform({1: 5, 2: 5, 3: 5})
    a[4] = None  # view 4 (an initial active view) gets nothing usable
    a[2] = ({1: 9, 2: 8, 3: 8}, 8.0)  # ranks best of all (s_v 8.3) and prefers T1
    ask = Scripted({"a": a})
    decider = Decider(FusionConfig(initial_views=[1, 4, 7]), VIEWS, render, ask)
    reply = await decider.decide(REQUEST.model_copy(update={"evaluators": ["a"]}))
    assert 4 not in reply.active_views
    assert (
        4,
        2,
    ) in reply.replacements  # the unranked active view goes first, the best unused one replaces it
    assert {v.view: v.alpha for v in reply.views if v.active}.keys() == set(reply.active_views)
    assert reply.chosen == 1


async def test_zero_clarity_everywhere_weights_views_equally():
    ask = Scripted({"a": uniform({1: 2, 2: 8, 3: 5}, clarity=0.0)})
    reply = await Decider(FusionConfig(), VIEWS, render, ask).decide(
        REQUEST.model_copy(update={"evaluators": ["a"]})
    )
    alphas = [v.alpha for v in reply.views if v.active]
    assert alphas == pytest.approx([1 / 3] * 3)
    assert reply.chosen == 2


async def test_a_failing_evaluator_is_left_out_with_its_reason_and_quorum_decides():
    ask = Scripted({"a": uniform({1: 2, 2: 8, 3: 5}), "b": uniform({1: 2, 2: 8, 3: 5})}, broken={"b"})
    reply = await Decider(FusionConfig(quorum=1), VIEWS, render, ask).decide(REQUEST)
    outcomes = {e.evaluator: e for e in reply.evaluators}
    assert outcomes["a"].ok and not outcomes["b"].ok and "timeout" in outcomes["b"].reason
    assert reply.chosen == 2
    strict = await Decider(FusionConfig(quorum=2), VIEWS, render, ask).decide(REQUEST)
    assert strict.chosen is None and "quorum is 2" in strict.reason


async def test_disagreement_between_evaluators_lowers_a_view_weight():
    agree = uniform({1: 6, 2: 4, 3: 4})
    a, b = dict(agree), dict(agree)
    a[7], b[7] = ({1: 10, 2: 4, 3: 4}, 5.0), ({1: 2, 2: 4, 3: 4}, 5.0)  # view 7: they disagree on T1
    reply = await Decider(
        FusionConfig(initial_views=[1, 4, 7]), VIEWS, render, Scripted({"a": a, "b": b})
    ).decide(REQUEST)
    views = {v.view: v for v in reply.views}
    assert views[7].sigma > 0 and views[1].sigma == 0
    assert views[7].alpha < views[1].alpha


async def test_eager_asks_every_view_lazy_stops_at_the_first_non_improvement():
    ranks = {1: 5, 2: 9, 3: 1, 4: 5, 5: 1, 6: 1, 7: 5, 8: 1}
    answers = {v: ({1: r, 2: r, 3: r}, 5.0) for v, r in ranks.items()}
    eager = Scripted({"a": answers})
    await Decider(FusionConfig(speculate=False), VIEWS, render, eager).decide(
        REQUEST.model_copy(update={"evaluators": ["a"]})
    )
    assert len(eager.calls) == 9
    lazy = Scripted({"a": answers})
    prior = [(2, 9.0), (3, 1.0), (5, 1.0)]
    reply = await Decider(FusionConfig(unused_views="lazy", speculate=False), VIEWS, render, lazy).decide(
        REQUEST.model_copy(update={"evaluators": ["a"], "view_prior": prior})
    )
    # 3 active ranked, view 2 (best prior) replaces one, view 3 does not beat the worst: stop, then the assessment
    assert [c[2] for c in lazy.calls if c[1] == "view"] == [(1,), (4,), (7,), (2,), (3,)]
    assert len(lazy.calls) == 6
    assert 2 in reply.active_views


async def test_the_sequential_reference_decides_the_same():
    ask = Scripted({"a": uniform({1: 3, 2: 7, 3: 5}), "b": uniform({1: 4, 2: 6, 3: 8})})
    parallel = await Decider(FusionConfig(), VIEWS, render, ask).decide(REQUEST)
    sequential = await Decider(FusionConfig(), VIEWS, *serialized(render, ask)).decide(REQUEST)
    assert parallel.chosen == sequential.chosen
    assert [s.score for s in parallel.scores] == pytest.approx([s.score for s in sequential.scores])


def _same_decision(one, other) -> None:
    assert one.chosen == other.chosen and one.active_views == other.active_views
    assert [s.score for s in one.scores] == pytest.approx([s.score for s in other.scores])
    assert one.signals == other.signals
    assert [v.model_dump() for v in one.views] == [v.model_dump() for v in other.views]


def _answers(ranks: dict[int, float], shift: int) -> dict[int, tuple[dict[int, float], float]]:
    """Per-view answers that rank view v at about ``ranks[v]`` and prefer a different candidate in each view, with a
    different clarity each: fusing any other set of views than the protocol's gives another decision."""
    return {
        v: ({1: r, 2: max(1, r - 1), 3: min(10, max(1, r + shift))}, 3.0 + v / 2) for v, r in ranks.items()
    }


def _asked_answers(reply) -> list[tuple[str, str, tuple[int, ...]]]:
    """What the step's recorded answers were about (``ag replay`` asks the recorded assessment again)."""
    return sorted((a.evaluator, a.kind, tuple(v.view for v in a.views)) for a in reply.assessments)


HIT_INCUMBENT = {1: 6, 4: 6, 7: 6, 2: 3, 3: 3, 5: 3, 6: 3, 8: 3}  # replacement keeps [1, 4, 7]
ONE_SWAP = {1: 6, 4: 2, 7: 6, 2: 9, 3: 3, 5: 3, 6: 3, 8: 3}  # view 2 replaces view 4: [1, 2, 7]
TWO_SWAPS = {1: 6, 4: 2, 7: 1, 2: 9, 3: 8, 5: 3, 6: 3, 8: 3}  # 2 replaces 7, then 3 replaces 4: [1, 3, 2]
# Last step's ranks: view 4 the lowest incumbent, view 2 the best unused, so [1, 2, 7] is the likeliest next set.
PRIOR = [(1, 6.0), (4, 5.0), (7, 6.0), (2, 5.5), (3, 3.0), (5, 3.0), (6, 3.0), (8, 3.0)]


@pytest.mark.parametrize(
    ("sets", "ranks", "expected", "rounds"),
    [
        pytest.param(1, HIT_INCUMBENT, "hit", 1, id="K1-incumbents-stay"),
        pytest.param(1, ONE_SWAP, "miss", 2, id="K1-view-2-replaces-view-4"),
        pytest.param(4, HIT_INCUMBENT, "hit", 1, id="K4-incumbents-stay"),
        pytest.param(4, ONE_SWAP, "hit", 1, id="K4-the-likeliest-swap-happens"),
        pytest.param(4, TWO_SWAPS, "miss", 2, id="K4-two-swaps-asked-again"),
    ],
)
async def test_a_speculative_hit_and_a_miss_decide_as_the_two_round_protocol(sets, ranks, expected, rounds):
    """With speculation the assessment of the incumbent views (and with speculate_sets = K, of the K - 1 likeliest
    sets one swap away) goes out in the ranking round: a hit uses the kept set's answer (one round), a miss asks the
    kept set again (two rounds); every speculated set not used is spent. The decision is the protocol's."""
    script = {"a": _answers(ranks, 1), "b": _answers(ranks, -1)}
    request = REQUEST.model_copy(update={"view_prior": PRIOR})
    protocol = Scripted(script)
    two_rounds = await Decider(FusionConfig(speculate=False), VIEWS, render, protocol).decide(request)
    speculating = Scripted(script)
    config = FusionConfig(speculate=True, speculate_sets=sets)
    reply = await Decider(config, VIEWS, render, speculating).decide(request)
    _same_decision(reply, two_rounds)
    assert _asked_answers(reply) == _asked_answers(two_rounds)
    assert reply.speculation == expected and reply.rounds == rounds and reply.speculated_sets == sets
    assert two_rounds.speculation == "off" and two_rounds.rounds == 2 and two_rounds.speculated_sets == 0
    evaluators = len(request.evaluators)
    spent = (
        sets - 1 if expected == "hit" else sets
    ) * evaluators  # one question per evaluator per set not used
    assert reply.speculative_calls == spent
    assert len(speculating.calls) == len(protocol.calls) + spent
    assert sum(e.calls for e in reply.evaluators) == sum(e.calls for e in two_rounds.evaluators) + spent
    asked = {c[2] for c in speculating.calls if c[1] == "assess"}
    assert (
        (1, 4, 7) in asked
        and tuple(reply.active_views) in asked
        and len(asked) == sets + (expected == "miss")
    )


def test_the_likeliest_sets_are_the_incumbent_then_one_swap_by_the_previous_ranks():
    prior = dict(PRIOR)
    assert likely_sets([1, 4, 7], VIEWS, prior, 1) == [[1, 4, 7]]
    # 2 for 4 (gap +0.5), then 2 for 1 or 7 (-0.5; the later position first), then 3 for 4 (-2.0)
    assert likely_sets([1, 4, 7], VIEWS, prior, 5) == [[1, 4, 7], [1, 2, 7], [1, 4, 2], [2, 4, 7], [1, 3, 7]]
    # Without a prior (an episode's first step) the order is fixed: the last position first, unused views by id.
    assert likely_sets([1, 4, 7], VIEWS, {}, 3) == [[1, 4, 7], [1, 4, 2], [1, 4, 3]]
    # No more than the sets one swap away: 3 positions x 5 unused views, and the incumbent.
    assert len(likely_sets([1, 4, 7], VIEWS, prior, 40)) == 16
    with pytest.raises(ValueError, match="speculate_sets"):
        likely_sets([1, 4, 7], VIEWS, prior, 0)


def test_several_speculated_sets_need_the_eager_policy():
    with pytest.raises(ValueError, match="speculate_sets = 2 needs unused_views = 'eager'"):
        FusionConfig(unused_views="lazy", speculate_sets=2)
    assert FusionConfig(unused_views="lazy", speculate_sets=1).speculate


def _relation_reply(name: str, per_view: dict[int, tuple[float, OrientationRelation | None]]) -> AssessReply:
    return AssessReply(
        evaluator=name, provider="scripted", kind="assess", latency_ms=0.0, template_version="test",
        signals=Signals(),
        views=[
            ViewAssessment(view=v, valid=True, clarity=q, scores=scores({1: 5, 2: 6}), relation=r)
            for v, (q, r) in per_view.items()
        ],
    )  # fmt: skip


def _align(object_axis: str, target_axis: str) -> OrientationRelation:
    return OrientationRelation(kind="align", object_axis=object_axis, target_axis=target_axis)


def test_the_relation_is_the_alpha_weighted_vote_of_its_meaning_over_the_active_views():
    weights = np.array([0.25, 0.35, 0.2, 0.2])
    # Views 1 and 4 say a quarter turn in two wordings (object +x along +y; object -y along +x), view 7 says none;
    # with view 7 clear and 1 and 4 murky, the quarter turn still has more weight (2 x 3 against 4).
    answers = {
        "a": _relation_reply("a", {1: (3.0, _align("+x", "+y")), 4: (3.0, _align("-y", "+x")), 7: (4.0, _align("+x", "+x"))}),
    }  # fmt: skip
    fused = fuse(
        [1, 2], [1, 4, 7], answers, asked=["a"], weights=weights, lambda_c=0.5, prompt="structured", quorum=1
    )
    assert fused.relation is not None and fused.relation.yaw_offset_deg == 90
    # A clearer view 7 outweighs them.
    answers["a"].views[2].clarity = 9.0
    fused = fuse(
        [1, 2], [1, 4, 7], answers, asked=["a"], weights=weights, lambda_c=0.5, prompt="structured", quorum=1
    )
    assert fused.relation.yaw_offset_deg == 0
    # An inactive view's answer never counts; tilts fuse by their weighted median.
    tilts = {
        "a": _relation_reply("a", {v: (5.0, OrientationRelation(kind="tilt", tilt_deg=t)) for v, t in ((1, 100), (4, 110), (7, 170), (2, 10))}),
    }  # fmt: skip
    fused = fuse(
        [1, 2], [1, 4, 7], tilts, asked=["a"], weights=weights, lambda_c=0.5, prompt="structured", quorum=1
    )
    assert fused.relation.kind == "tilt" and fused.relation.tilt_deg == 110
    # No relation in any answer: none is passed on.
    plain = {"a": _relation_reply("a", {1: (5.0, None), 4: (5.0, None), 7: (5.0, None)})}
    fused = fuse(
        [1, 2], [1, 4, 7], plain, asked=["a"], weights=weights, lambda_c=0.5, prompt="structured", quorum=1
    )
    assert fused.relation is None
