"""One decision step: render the views, rank them, replace views, assess the active layout, fuse, choose.

``Decider`` takes its two collaborators as async callables (render some views, ask one evaluator), so the same
logic runs behind the Zenoh service and in a benchmark's sequential reference. Every evaluator call of one round is
issued concurrently; a failing or slow evaluator is left out of the step with its reason, and with fewer than
``quorum`` valid evaluators the step returns ``chosen=None``: the robot does not move.
"""

from __future__ import annotations

import asyncio
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from typing import TypeVar

import numpy as np

from services.fusion import equations as eq
from services.fusion.config import FusionConfig
from shared.errors import AGError
from shared.imaging import compose_layout, decode_png, encode_png
from shared.messages import (
    LAYOUT_VIEW,
    AssessReply,
    AssessRequest,
    CandidateScore,
    DecideReply,
    DecideRequest,
    EvaluatorOutcome,
    Signals,
    ViewAssessment,
    ViewImage,
    ViewScore,
)

T = TypeVar("T")
RenderFn = Callable[[DecideRequest, list[int]], Awaitable[dict[int, ViewImage]]]
AskFn = Callable[[str, AssessRequest], Awaitable[AssessReply]]


class _Ledger:
    """Per-evaluator bookkeeping for one step: calls, tokens, failures."""

    def __init__(self, evaluators: list[str]) -> None:
        self.outcomes = {name: EvaluatorOutcome(evaluator=name, ok=True) for name in evaluators}
        self.replies: list[AssessReply] = []

    def record(self, name: str, reply: AssessReply | None, error: str | None, latency_ms: float) -> None:
        outcome = self.outcomes[name]
        outcome.latency_ms = max(outcome.latency_ms, latency_ms)
        if reply is not None:
            self.replies.append(reply)
            outcome.calls += max(1, reply.usage.calls)
            outcome.prompt_tokens += reply.usage.prompt_tokens
            outcome.completion_tokens += reply.usage.completion_tokens
            outcome.cost_usd += reply.usage.cost_usd
        if error is not None:
            outcome.calls += 1
            outcome.ok = False
            outcome.reason = outcome.reason or error


def _question(
    request: DecideRequest, kind: str, prompt: str, views: list[int], image: bytes
) -> AssessRequest:
    """One evaluator question of this step: a single view (``view``) or the active-view layout (``assess``)."""
    return AssessRequest(
        episode_id=request.episode_id,
        step=request.step,
        version=request.version,
        kind=kind,  # type: ignore[arg-type]
        prompt=prompt,  # type: ignore[arg-type]
        task=request.task,
        segments=request.segments,
        views=views,
        images=[image] if image else [],
        seed=request.seed,
    )


def _valid(answer: ViewAssessment, ids: set[int], prompt: str) -> bool:
    if not answer.valid:
        return False
    if prompt == "pivot":
        return bool(answer.picks) and set(answer.picks) <= ids
    return {s.id for s in answer.scores} == ids and len(answer.scores) == len(ids)


class Decider:
    """One decision step. ``concurrent=False`` issues every request one at a time (the benchmark's reference)."""

    def __init__(
        self, config: FusionConfig, views: list[int], render: RenderFn, ask: AskFn, concurrent: bool = True
    ) -> None:
        self.config = config
        self.views = sorted(views)
        self.weights = eq.check_weights(config.weights)
        self._render = render
        self._ask = ask
        self.concurrent = concurrent

    async def _gather(self, *calls: Awaitable[T]) -> list[T]:
        if self.concurrent:
            return list(await asyncio.gather(*calls))
        return [await call for call in calls]

    def _start_views(self, request: DecideRequest) -> list[int]:
        active = [v for v in request.active_views if v in self.views] or [
            v for v in self.config.initial_views if v in self.views
        ]
        active = active[: self.config.active_views]
        for v in self.views:  # top up when the configured start has fewer views than active_views
            if len(active) >= self.config.active_views:
                break
            if v not in active:
                active.append(v)
        return active

    async def decide(self, request: DecideRequest) -> DecideReply:
        started = time.perf_counter()
        timings: dict[str, float] = {}
        ids = [s.id for s in request.segments]
        id_set = set(ids)
        ledger = _Ledger(request.evaluators)
        prompt = {"svt": "holistic", "pivot": "pivot"}.get(request.variant, "structured")
        # AG-MVECW and the PIVOT-style baseline look through one canonical view: no ranking, no replacement.
        single_view = request.variant in ("mvecw", "pivot")
        lazy = self.config.unused_views == "lazy"
        active = [self.config.canonical_view] if single_view else self._start_views(request)
        first = active if single_view or lazy else self.views

        t = time.perf_counter()
        images = await self._render(request, first) if self.config.render else {}
        timings["render_ms"] = (time.perf_counter() - t) * 1000

        rank: dict[int, float] = {}
        swaps: list[tuple[int, int]] = []
        if not single_view:
            t = time.perf_counter()
            rank.update(await self._rank(request, first, images, prompt, ledger, id_set))
            if lazy:
                prior = dict(request.view_prior)
                active, swaps = await self._lazy_replace(
                    request, active, rank, prior, images, prompt, ledger, id_set, timings
                )
            else:
                active, swaps = eq.replace_views(active, rank, [v for v in self.views if v not in active])
            active = [v for v in active if v in rank] or active
            timings["rank_ms"] = (time.perf_counter() - t) * 1000

        t = time.perf_counter()
        layout_png = (
            encode_png(compose_layout([decode_png(images[v].png) for v in active], active, ids))
            if self.config.render
            else b""
        )
        assess = _question(request, "assess", prompt, active, layout_png)
        answers = await self._ask_all(request.evaluators, assess, ledger)
        timings["assess_ms"] = (time.perf_counter() - t) * 1000

        t = time.perf_counter()
        reply = self._fuse(request, ids, id_set, active, rank, swaps, answers, ledger, prompt)
        timings["fuse_ms"] = (time.perf_counter() - t) * 1000
        timings["total_ms"] = (time.perf_counter() - started) * 1000
        reply.timings_ms = timings
        if self.config.render:
            reply.images = [images[v] for v in active] + [
                ViewImage(view=LAYOUT_VIEW, png=layout_png, width=0, height=0)
            ]
        return reply

    # -------------------------------------------------------------------------------------------- asking
    async def _ask_all(
        self, evaluators: list[str], request: AssessRequest, ledger: _Ledger
    ) -> dict[str, AssessReply]:
        async def one(name: str) -> tuple[str, AssessReply | None]:
            t = time.perf_counter()
            try:
                reply = await self._ask(name, request)
            except AGError as exc:
                ledger.record(name, None, f"{exc.code}: {exc.message}", (time.perf_counter() - t) * 1000)
                return name, None
            ledger.record(name, reply, None, (time.perf_counter() - t) * 1000)
            return name, reply

        results = await self._gather(*(one(name) for name in evaluators))
        return {name: reply for name, reply in results if reply is not None}

    async def _rank(
        self,
        request: DecideRequest,
        views: list[int],
        images: dict[int, ViewImage],
        prompt: str,
        ledger: _Ledger,
        id_set: set[int],
    ) -> dict[int, float]:
        """Eq. 1 for each of ``views``: single-view prompts to every evaluator, all concurrently."""

        per_view = await self._gather(
            *(
                self._ask_all(
                    request.evaluators,
                    _question(request, "view", prompt, [v], images[v].png if v in images else b""),
                    ledger,
                )
                for v in views
            )
        )
        rank: dict[int, float] = {}
        ids = sorted(id_set)
        for view, answers in zip(views, per_view, strict=True):
            stack = [self._matrix(a, view, ids, prompt) for a in answers.values()]
            stack = [m for m in stack if m is not None]
            if stack:
                rank[view] = eq.view_rank(np.stack(stack), self.weights)
        return rank

    async def _lazy_replace(
        self,
        request: DecideRequest,
        active: list[int],
        rank: dict[int, float],
        prior: dict[int, float],
        images: dict[int, ViewImage],
        prompt: str,
        ledger: _Ledger,
        id_set: set[int],
        timings: dict[str, float],
    ) -> tuple[list[int], list[tuple[int, int]]]:
        """Score unused views only as the replacement loop needs them (the paper's protocol, fewer calls).

        Unused views are tried best-first by last step's rank (unranked ones after, by id); each one that beats the
        worst active view replaces it and the next is tried; the first that does not ends the loop, since the rest
        are expected to rank lower still.
        """
        active = list(active)
        swaps: list[tuple[int, int]] = []
        unused = sorted((v for v in self.views if v not in active), key=lambda v: (-prior.get(v, -np.inf), v))
        for view in unused:
            t = time.perf_counter()
            if self.config.render:
                images.update(await self._render(request, [view]))
            timings["render_ms"] = timings.get("render_ms", 0.0) + (time.perf_counter() - t) * 1000
            rank.update(await self._rank(request, [view], images, prompt, ledger, id_set))
            if view not in rank:
                continue  # no valid answer for this view: it cannot enter, try the next
            worst = min(active, key=lambda v: (rank.get(v, -np.inf), -v))
            if rank[view] <= rank.get(worst, -np.inf):
                break
            active[active.index(worst)] = view
            swaps.append((worst, view))
        return active, swaps

    @staticmethod
    def _matrix(reply: AssessReply, view: int, ids: list[int], prompt: str) -> np.ndarray | None:
        """(|F|, 4) scores of one evaluator in one view, or None when that answer is not valid."""
        for answer in reply.views:
            if answer.view != view:
                continue
            if prompt == "pivot" or not _valid(answer, set(ids), prompt):
                return None
            by_id = {s.id: s.as_vector() for s in answer.scores}
            return np.stack([by_id[i] for i in ids])
        return None

    # -------------------------------------------------------------------------------------------- fusion
    def _fuse(
        self,
        request: DecideRequest,
        ids: list[int],
        id_set: set[int],
        active: list[int],
        rank: dict[int, float],
        swaps: list[tuple[int, int]],
        answers: dict[str, AssessReply],
        ledger: _Ledger,
        prompt: str,
    ) -> DecideReply:
        for name, reply in answers.items():
            if not any(_valid(a, id_set, prompt) for a in reply.views if a.view in active):
                ledger.outcomes[name].ok = False
                ledger.outcomes[name].reason = (
                    ledger.outcomes[name].reason or "no valid view in its assessment"
                )
        valid_evaluators = [n for n, r in answers.items() if ledger.outcomes[n].ok]
        view_scores = [ViewScore(view=v, rank_score=rank.get(v), active=v in active) for v in self.views]
        base = dict(
            views=view_scores,
            active_views=active,
            replacements=swaps,
            evaluators=list(ledger.outcomes.values()),
            assessments=ledger.replies,
        )
        if len(valid_evaluators) < self.config.quorum:
            reasons = "; ".join(
                f"{o.evaluator}: {o.reason or 'no answer'}" for o in ledger.outcomes.values() if not o.ok
            )
            return DecideReply(
                chosen=None,
                scores=[],
                signals=Signals(),
                reason=f"{len(valid_evaluators)} of {len(request.evaluators)} evaluators gave valid answers, "
                f"quorum is {self.config.quorum} ({reasons})",
                **base,
            )
        if prompt == "pivot":
            return self._pivot(ids, answers, valid_evaluators, base)

        per_view: dict[int, np.ndarray] = {}
        clarity: dict[int, float] = {}
        sigma: dict[int, float] = {}
        for view in active:
            stack, qs = [], []
            for name in valid_evaluators:
                matrix = self._matrix(answers[name], view, ids, prompt)
                if matrix is None:
                    continue
                stack.append(matrix)
                qs.append(next(a.clarity for a in answers[name].views if a.view == view))
            if stack:
                per_view[view] = np.stack(stack)
                clarity[view] = float(np.mean(qs))
                sigma[view] = eq.disagreement(per_view[view], self.weights)
        alpha = eq.fusion_weights(clarity, sigma, self.config.lambda_c)
        criteria = eq.fused_criteria(per_view, alpha)
        scores = eq.weighted(criteria, self.weights)
        chosen = ids[int(np.argmax(scores))]
        for vs in view_scores:
            if vs.view in per_view:
                vs.clarity, vs.sigma, vs.alpha = clarity[vs.view], sigma[vs.view], alpha[vs.view]
        return DecideReply(
            chosen=chosen,
            scores=[
                CandidateScore(id=i, score=float(s), criteria=tuple(float(c) for c in k))  # type: ignore[arg-type]
                for i, s, k in zip(ids, scores, criteria, strict=True)
            ],
            signals=self._vote([answers[n].signals for n in valid_evaluators]),
            **base,
        )

    def _pivot(
        self, ids: list[int], answers: dict[str, AssessReply], valid: list[str], base: dict
    ) -> DecideReply:
        """PIVOT-style selection: Borda count of the evaluators' ranked picks."""
        points: Counter[int] = Counter()
        for name in valid:
            for answer in answers[name].views:
                for rank, cid in enumerate(answer.picks):
                    points[cid] += len(answer.picks) - rank
        chosen = max(ids, key=lambda c: (points[c], -c))
        return DecideReply(
            chosen=chosen,
            scores=[CandidateScore(id=i, score=float(points[i])) for i in ids],
            signals=self._vote([answers[n].signals for n in valid]),
            **base,
        )

    @staticmethod
    def _vote(signals: list[Signals | None]) -> Signals:
        """Majority of the evaluators' global signals; a tie keeps the gripper still and the stage as it is."""
        present = [s for s in signals if s is not None]
        if not present:
            return Signals()
        gripper = Counter(s.gripper for s in present).most_common()
        top = gripper[0][0] if len(gripper) == 1 or gripper[0][1] > gripper[1][1] else "none"
        half = len(present) / 2
        return Signals(
            gripper=top,
            stage_transition=sum(s.stage_transition for s in present) > half,
            task_complete=sum(s.task_complete for s in present) > half,
        )
