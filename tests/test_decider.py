"""The decision step's logic with scripted evaluators: invalid answers, zero clarity, quorum, replacement, calls.

The Decider takes its collaborators (render some views, ask one evaluator) as async callables; here they are small
scripted functions in place of the render farm and the VLMs, so every edge case can be set up exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.cli.bench.latency import serialized
from services.fusion.config import FusionConfig
from services.fusion.decider import Decider
from services.fusion.fuse import fuse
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


@pytest.mark.parametrize(
    ("ranks", "expected"),
    [
        pytest.param({1: 6, 4: 6, 7: 6, 2: 3, 3: 3, 5: 3, 6: 3, 8: 3}, "hit", id="incumbents-stay"),
        pytest.param({1: 6, 4: 2, 7: 6, 2: 9, 3: 3, 5: 3, 6: 3, 8: 3}, "miss", id="view-2-replaces-view-4"),
    ],
)
async def test_a_speculative_hit_and_a_miss_decide_as_the_two_round_protocol(ranks, expected):
    """With speculation the incumbent views' assessment goes out in the ranking round: a hit uses it (one round),
    a miss asks the new set again (two rounds, the speculative calls spent); the decision is the protocol's."""

    def answers(shift):
        return {v: ({1: r, 2: max(1, r - 1), 3: min(10, r + shift)}, 5.0) for v, r in ranks.items()}

    script = {"a": answers(1), "b": answers(-1)}
    protocol = Scripted(script)
    two_rounds = await Decider(FusionConfig(speculate=False), VIEWS, render, protocol).decide(REQUEST)
    speculating = Scripted(script)
    reply = await Decider(FusionConfig(speculate=True), VIEWS, render, speculating).decide(REQUEST)
    _same_decision(reply, two_rounds)
    assert reply.speculation == expected and two_rounds.speculation == "off" and two_rounds.rounds == 2
    asked = [c for c in speculating.calls if c[1] == "assess"]
    if expected == "hit":
        assert reply.rounds == 1 and reply.speculative_calls == 0 and len(asked) == 2
        assert len(speculating.calls) == len(protocol.calls)  # not a call more than the protocol
    else:
        assert reply.rounds == 2 and reply.speculative_calls == 2  # one speculative question per evaluator
        assert {c[2] for c in asked} == {(1, 4, 7), tuple(reply.active_views)}
        assert len(speculating.calls) == len(protocol.calls) + 2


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
