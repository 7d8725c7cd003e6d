"""One decision step: render the views, rank them, replace views, assess the active layout, fuse, choose.

``Decider`` takes its two collaborators as async callables (render some views, ask one evaluator), so the same
logic runs behind the Zenoh service and in a benchmark that serializes the calls (``ag bench latency``'s sequential
reference). Every evaluator call of one round is issued concurrently; a failing or slow evaluator is left out of
the step with its reason, and with fewer than ``quorum`` valid evaluators the step returns ``chosen=None``: the
robot does not move. The fusion itself is ``services.fusion.fuse``, which ``ag replay`` uses too.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable

import numpy as np

from services.fusion import equations as eq
from services.fusion.fuse import fuse, score_matrix
from services.fusion.speculation import likely_sets
from shared.errors import AGError
from shared.imaging import compose_layout, decode_png, encode_png
from shared.messages import (
    LAYOUT_VIEW,
    AssessReply,
    AssessRequest,
    CandidateScore,
    ConfirmReply,
    ConfirmRequest,
    DecideReply,
    DecideRequest,
    EvaluatorOutcome,
    PromptKind,
    ViewImage,
    ViewScore,
    check_weights,
    prompt_for,
)
from shared.settings.fusion import FusionConfig

RenderFn = Callable[[DecideRequest, list[int]], Awaitable[dict[int, ViewImage]]]
AskFn = Callable[[str, AssessRequest], Awaitable[AssessReply]]


class _Ledger:
    """Per-evaluator bookkeeping for one step: calls, tokens, failures."""

    def __init__(self, evaluators: list[str]) -> None:
        self.outcomes = {name: EvaluatorOutcome(evaluator=name, ok=True) for name in evaluators}
        self.replies: list[AssessReply] = []

    def merge(self, other: _Ledger, spent_only: bool = False) -> int:
        """Take ``other``'s records in (all of them; ``spent_only``: only what it cost); returns its calls."""
        calls = 0
        for name, theirs in other.outcomes.items():
            mine = self.outcomes[name]
            calls += theirs.calls
            mine.calls += theirs.calls
            mine.prompt_tokens += theirs.prompt_tokens
            mine.completion_tokens += theirs.completion_tokens
            mine.cost_usd += theirs.cost_usd
            mine.latency_ms = max(mine.latency_ms, theirs.latency_ms)
            mine.adapted = sorted({*mine.adapted, *theirs.adapted})
            if not spent_only:
                mine.answered = mine.answered or theirs.answered
                if not theirs.ok:
                    mine.ok = False
                    mine.reason = mine.reason or theirs.reason
        if not spent_only:
            self.replies += other.replies
        return calls

    def record(self, name: str, reply: AssessReply | None, error: str | None, latency_ms: float) -> None:
        outcome = self.outcomes[name]
        outcome.latency_ms = max(outcome.latency_ms, latency_ms)
        if reply is not None:
            outcome.answered = True
            self.replies.append(reply)
            outcome.calls += max(1, reply.usage.calls)
            outcome.prompt_tokens += reply.usage.prompt_tokens
            outcome.completion_tokens += reply.usage.completion_tokens
            outcome.cost_usd += reply.usage.cost_usd
            outcome.adapted = sorted({*outcome.adapted, *reply.adapted})
        if error is not None:
            outcome.calls += 1
            outcome.ok = False
            outcome.reason = outcome.reason or error


def _question(
    request: DecideRequest, kind: str, prompt: str, views: list[int], image: bytes, insets: int
) -> AssessRequest:
    """One evaluator question of this step: a single view (``view``) or the active-view layout (``assess``);
    ``insets``: the most detail insets its images were drawn with in a view (0: none)."""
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
        insets=insets if image else 0,
    )


class Decider:
    """One decision step, every render and evaluator call of a round issued at once."""

    def __init__(
        self, config: FusionConfig, views: list[int], render: RenderFn, ask: AskFn, insets: int = 0
    ) -> None:
        self.config = config
        # The most detail insets a render carries in a view ([render.inset]; 0: none): every question says so.
        self.insets = insets
        self.views = sorted(views)
        self.weights = check_weights(config.weights)
        self._render = render
        self._ask = ask

    def start_views(self, previous: list[int]) -> list[int]:
        """The step's active views: the previous step's (those configured), else the configured start, topped up."""
        active = [v for v in previous if v in self.views] or [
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
        prompt = prompt_for(request.variant)
        # AG-MVECW and the PIVOT-style baseline look through one canonical view: no ranking, no replacement.
        single_view = request.variant in ("mvecw", "pivot")
        lazy = self.config.unused_views == "lazy"
        active = [self.config.canonical_view] if single_view else self.start_views(request.active_views)
        first = active if single_view or lazy else self.views

        t = time.perf_counter()
        images = await self._render(request, first) if self.config.render else {}
        timings["render_ms"] = (time.perf_counter() - t) * 1000
        decoded: dict[int, np.ndarray] = {}  # each view's pixels, decoded once for every layout of the step

        rank: dict[int, float] = {}
        swaps: list[tuple[int, int]] = []
        rounds = 0
        # Speculation: the assessment of the sets Eq. 1's replacement is likely to keep (the incumbent first) goes
        # out with the ranking questions. Each is the question the protocol asks when replacement keeps that set
        # (the same images, ids, views, seed), so the answer for the set it keeps is the protocol's answer; when it
        # keeps none of them the kept set is asked as before.
        speculated: dict[tuple[int, ...], asyncio.Task[tuple[dict[str, AssessReply], _Ledger, bytes]]] = {}
        prior = dict(request.view_prior)
        if not single_view and self.config.speculate:
            count = self.config.speculate_sets if not lazy else 1
            for views in likely_sets(active, self.views, prior, count):
                speculated[tuple(views)] = asyncio.create_task(
                    self._assess(request, views, images, ids, prompt, decoded)
                )
        try:
            if not single_view:
                t = time.perf_counter()
                rank.update(await self._rank(request, first, images, prompt, ledger, id_set))
                rounds += 1
                if lazy:
                    active, swaps, tries = await self._lazy_replace(
                        request, active, rank, prior, images, prompt, ledger, id_set, timings
                    )
                    rounds += tries
                else:
                    active, swaps = eq.replace_views(active, rank, [v for v in self.views if v not in active])
                active = [v for v in active if v in rank] or active
                timings["rank_ms"] = (time.perf_counter() - t) * 1000

            t = time.perf_counter()
            asked = len(speculated)
            outcome = "off" if not speculated else "hit" if tuple(active) in speculated else "miss"
            if outcome == "hit":
                answers, used, layout_png = await speculated.pop(tuple(active))
            else:
                answers, used, layout_png = await self._assess(request, active, images, ids, prompt, decoded)
                rounds += 1
            ledger.merge(used)
            # The other speculative questions went out with the ranking round and end with it: wait for them so that
            # what they cost (calls, tokens, money) is on the record, their answers and failures not part of the step.
            spent = 0
            for task in speculated.values():
                spent += ledger.merge((await task)[1], spent_only=True)
            timings["assess_ms"] = (time.perf_counter() - t) * 1000
        finally:
            for task in speculated.values():  # a step that failed part-way leaves no question behind
                task.cancel()

        t = time.perf_counter()
        reply = self._fuse(request, ids, active, rank, swaps, answers, ledger, prompt)
        timings["fuse_ms"] = (time.perf_counter() - t) * 1000
        timings["total_ms"] = (time.perf_counter() - started) * 1000
        reply.timings_ms = timings
        reply.speculation, reply.rounds, reply.speculative_calls = outcome, rounds, spent  # type: ignore[assignment]
        reply.speculated_sets = asked
        if self.config.render:
            reply.images = [images[v] for v in active] + [
                ViewImage(view=LAYOUT_VIEW, png=layout_png, width=0, height=0)
            ]
        return reply

    async def _assess(
        self,
        request: DecideRequest,
        views: list[int],
        images: dict[int, ViewImage],
        ids: list[int],
        prompt: PromptKind,
        decoded: dict[int, np.ndarray],
    ) -> tuple[dict[str, AssessReply], _Ledger, bytes]:
        """The assessment question about ``views`` side by side, to every evaluator: answers, bookkeeping, layout."""
        layout_png = b""
        if self.config.render:
            for v in views:
                if v not in decoded:
                    decoded[v] = decode_png(images[v].png)
            # In a thread (OpenCV lets go of the GIL): with several speculated sets, composing and encoding their
            # layouts on the event loop would hold back the ranking questions of the same round.
            layout_png = await asyncio.to_thread(
                lambda: encode_png(compose_layout([decoded[v] for v in views], views, ids))
            )
        ledger = _Ledger(request.evaluators)
        question = _question(request, "assess", prompt, views, layout_png, self.insets)
        return await self._ask_all(request.evaluators, question, ledger), ledger, layout_png

    # ---------------------------------------------------------------------------------------- completion
    async def confirm(
        self, request: ConfirmRequest, views: list[int], images: dict[int, ViewImage]
    ) -> ConfirmReply:
        """The completion check: ``views`` of the state (rendered without candidates, or none with rendering off)
        side by side, one question to every evaluator; more than half of those that answered decide."""
        layout_png, size = b"", (0, 0)
        if self.config.render:
            decoded = [decode_png(images[v].png) for v in views]
            layout = await asyncio.to_thread(compose_layout, decoded, views, [])
            layout_png, size = await asyncio.to_thread(encode_png, layout), (layout.shape[1], layout.shape[0])
        ledger = _Ledger(request.evaluators)
        question = AssessRequest(
            episode_id=request.episode_id,
            step=request.step,
            version=request.version,
            kind="confirm",
            task=request.task,
            views=views,
            images=[layout_png] if layout_png else [],
            seed=request.seed,
        )
        replies = await self._ask_all(request.evaluators, question, ledger)
        answers = {name: r.completion for name, r in sorted(replies.items()) if r.completion is not None}
        for name, reply in replies.items():
            if reply.completion is None:
                ledger.outcomes[name].ok = False
                ledger.outcomes[name].reason = reply.reason or "no usable completion answer"
        image = (
            [ViewImage(view=LAYOUT_VIEW, png=layout_png, width=size[0], height=size[1])] if layout_png else []
        )
        evaluators = list(ledger.outcomes.values())
        if not answers:
            reasons = "; ".join(f"{o.evaluator}: {o.reason}" for o in evaluators if o.reason) or "no answer"
            return ConfirmReply(
                confirmed=None, evaluators=evaluators, views=views, images=image, reason=reasons
            )
        confirmed = sum(a.complete for a in answers.values()) > len(answers) / 2
        named = [
            a.unfinished_stage for a in answers.values() if not a.complete and a.unfinished_stage is not None
        ]
        # The stage most refusers name; of equally named ones the earliest: going back too far costs steps, going
        # back too little leaves the work undone.
        stage = min(set(named), key=lambda s: (-named.count(s), s)) if named and not confirmed else None
        votes = (
            f"{sum(a.complete for a in answers.values())} of {len(answers)} answering evaluators say complete"
        )
        return ConfirmReply(
            confirmed=confirmed,
            unfinished_stage=stage,
            answers=answers,
            evaluators=evaluators,
            views=views,
            images=image,
            reason=votes,
        )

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

        results = await asyncio.gather(*(one(name) for name in evaluators))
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

        per_view = await asyncio.gather(
            *(
                self._ask_all(
                    request.evaluators,
                    _question(
                        request, "view", prompt, [v], images[v].png if v in images else b"", self.insets
                    ),
                    ledger,
                )
                for v in views
            )
        )
        rank: dict[int, float] = {}
        ids = sorted(id_set)
        for view, answers in zip(views, per_view, strict=True):
            stack = [score_matrix(a, view, ids, prompt) for a in answers.values()]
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
    ) -> tuple[list[int], list[tuple[int, int]], int]:
        """Score unused views only as the replacement loop needs them (the paper's protocol, fewer calls).

        Unused views are tried best-first by last step's rank (unranked ones after, by id); each one that beats the
        worst active view replaces it and the next is tried; the first that does not ends the loop, since the rest
        are expected to rank lower still. Also returns the rounds of questions this took.
        """
        active = list(active)
        swaps: list[tuple[int, int]] = []
        tries = 0
        unused = sorted((v for v in self.views if v not in active), key=lambda v: (-prior.get(v, -np.inf), v))
        for view in unused:
            tries += 1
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
        return active, swaps, tries

    # -------------------------------------------------------------------------------------------- fusion
    def _fuse(
        self,
        request: DecideRequest,
        ids: list[int],
        active: list[int],
        rank: dict[int, float],
        swaps: list[tuple[int, int]],
        answers: dict[str, AssessReply],
        ledger: _Ledger,
        prompt: PromptKind,
    ) -> DecideReply:
        fused = fuse(
            ids,
            active,
            answers,
            asked=request.evaluators,
            weights=self.weights,
            lambda_c=self.config.lambda_c,
            prompt=prompt,
            quorum=self.config.quorum,
            failed={o.evaluator: o.reason for o in ledger.outcomes.values() if not o.ok},
        )
        for name, why in fused.invalid.items():
            ledger.outcomes[name].ok = False
            ledger.outcomes[name].reason = ledger.outcomes[name].reason or why
        views = [
            ViewScore(
                view=v,
                rank_score=rank.get(v),
                active=v in active,
                clarity=fused.clarity.get(v),
                sigma=fused.sigma.get(v),
                alpha=fused.alpha.get(v),
            )
            for v in self.views
        ]
        return DecideReply(
            chosen=fused.chosen,
            scores=[
                CandidateScore(id=i, score=s, criteria=fused.criteria.get(i)) for i, s in fused.scores.items()
            ],
            signals=fused.signals,
            relation=fused.relation,
            reason=fused.reason,
            views=views,
            active_views=active,
            replacements=swaps,
            evaluators=list(ledger.outcomes.values()),
            assessments=ledger.replies,
        )
