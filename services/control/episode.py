"""The receding-horizon episode loop (paper §III; docs/architecture.md, "One planning step"), run by control.

Per step: sample proposals (score-guided prior, N/R/θ schedule) -> the twin filters whole segments -> fusion renders,
asks every evaluator and fuses (Eq. 1-3, 7) -> the twin validates the chosen segment with physics (rollback on
failure) -> the step is committed to the store -> the executor executes exactly the validated waypoints and gripper
command -> signals advance the stage or end the episode. Every request crosses Zenoh with an explicit deadline.

What a step needs from the services (the bus, the record and store, events, the twin's reset and filter) is the
episode's ``EpisodeSession`` (services/control/session.py), which a ``policy:<name>`` episode's loop
(services/control/policy_loop.py) and the safety path (services/control/execution.py) share; this module holds only
the planner's loop and its state (the sampler, the RNG, the relation, the step in flight).
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import functools
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import replace
from typing import Any

import numpy as np

from services.control import rules
from services.control.completion import check_completion
from services.control.execution import execute, validate
from services.control.planner import (
    DirectionalPrior,
    MotionConstraint,
    ProposalSampler,
    Schedule,
    motion_constraint,
    schedule,
    step_budget,
)
from services.control.policy_loop import PolicyEpisode
from services.control.progress import InFlight, Outcome, Progress
from services.control.records import EpisodeRecord, StepRecord
from services.control.session import EpisodeSession, add_ms
from services.control.store import EpisodeStore
from shared import keys
from shared.bus import Bus
from shared.errors import AGError, NoResponder, RequestTimeout
from shared.messages import (
    DecideReply,
    DecideRequest,
    EpisodeEvent,
    JudgedBy,
    OrientationRelation,
    Proposal,
    Segment,
    TwinState,
    ValidateReply,
    policy_name,
)
from shared.settings.project import ProjectConfig

log = logging.getLogger("ag.control")


class _Outage(Exception):
    """Nothing was decided because nobody answered (fusion gone, or every evaluator silent): not an opinion."""


class EpisodeRunner:
    """Runs one episode to its end; ``abort()`` stops it between or during steps and stops the robot."""

    def __init__(
        self,
        bus: Bus,
        config: ProjectConfig,
        store: EpisodeStore,
        record: EpisodeRecord,
        on_event: Callable[[EpisodeEvent], None],
        on_step: Callable[[StepRecord], None] = lambda step: None,
    ) -> None:
        self.session = EpisodeSession(bus, config, store, record, on_event, on_step)
        self.config, self.record, self.task = config, record, self.session.task
        self.sampler = ProposalSampler(config.planner)
        self.rng = np.random.default_rng(record.seed)
        # The orientation relation the evaluators last judged, and for which stage: the next filter of that stage
        # turns it into the TCP's orientation target (paper §III-C; a stage transition makes it stale).
        self._relation: tuple[int, OrientationRelation] | None = None
        self._in_flight: InFlight | None = None  # plan-ahead: the step the robot is executing
        # Steps that leave no trace in the serial loop's numbering (``StepRecord.serial_index``): planned ahead and
        # discarded, or an outage (nobody answered), so far.
        self._skipped = 0
        self.fusion_key = keys.FUSION_DECIDE.key(config.cell, config.fusion.instance)

    def abort(self, reason: str) -> None:
        """Stop the episode between or during steps; ``run()`` then stops the robot."""
        self.session.abort(reason)

    # ----------------------------------------------------------------------------------------------- run
    async def run(self) -> EpisodeRecord:
        record = self.record
        record.status = "running"
        self.session.store.save_episode(record)
        self.session.event("started", task=record.task, variant=record.variant, seed=record.seed)
        try:
            name = policy_name(record.variant)
            # A policy:<name> episode: an external VLA's actions through the same filter, gate and executor.
            loop = (
                self._loop() if name is None else PolicyEpisode(self.session, self.config.policy(name)).run()
            )
            status, reason = await loop
        except asyncio.CancelledError:
            status, reason = "aborted", self.session.abort_reason or "cancelled"
            status, reason = await self.session.stop_robot(status, reason)
        except AGError as exc:
            status, reason = "failed", f"{type(exc).__name__}: {exc.message}"
            status, reason = await self.session.stop_robot(status, reason)
        except Exception as exc:  # a bug must still end the episode cleanly and stop the robot
            log.exception("episode %s crashed", record.id)
            status, reason = "failed", f"internal error: {type(exc).__name__}: {exc}"
            status, reason = await self.session.stop_robot(status, reason)
        record.status = status  # type: ignore[assignment]
        record.reason = reason
        if record.judged_by is None:
            record.judged_by = self._judge_of_world()
        record.finished_at = time.time()
        self.session.store.save_episode(record)
        self.session.event("finished", status=status, reason=reason, steps=len(record.steps))
        log.info("episode %s %s: %s", record.id, status, reason)
        return record

    def _judge_of_world(self) -> JudgedBy:
        """Who sees the task here: the backend's world where its replies judge the task (the simulated world), else
        only the twin's simulation (a dry run, the real robot, whose objects the executor cannot see)."""
        judged = [s.execution.get("task_success") for s in self.record.steps if s.execution]
        if judged:
            return "world" if any(j is not None for j in judged) else "twin"
        return "world" if self.record.backend == "sim" else "twin"

    def _judge(self, index: int, step: StepRecord) -> tuple[str, str]:
        """The outcome of an episode the evaluators declared complete, judged where the task can be seen.

        The simulated world judges its own state. Where only the twin can (a dry run, the real robot), the twin's
        word is not a success: the episode is ``completed`` and a person's verdict makes it succeeded or failed.
        """
        record = self.record
        world = step.execution.get("task_success")
        if world is not None:
            record.judged_by = "world"
            if world:
                return "succeeded", f"task complete after {index + 1} steps"
            detail = step.execution.get("task_detail") or step.outcome
            return "failed", f"the evaluators signalled completion but the task is not achieved: {detail}"
        record.judged_by = "twin"
        if step.validation.get("task_success"):
            return "completed", (
                f"the twin judges the task complete after {index + 1} steps; awaiting a person's verdict "
                f"(POST /episodes/{record.id}/verdict)"
            )
        return "failed", "the evaluators signalled completion but the twin judges the task not achieved"

    async def _loop(self) -> tuple[str, str]:
        progress = Progress(state=await self.session.begin())
        if (
            self.config.resync_enabled
        ):  # the world is at rest after the begin: re-register before the first step
            progress.rest_since = time.time()
        try:
            return await self._steps(progress)
        finally:
            if self._in_flight is not None and not self._in_flight.task.done():
                # Ending early (abort, an error) with a segment still running: stop waiting for it; run() stops
                # the robot next. Its step stays recorded as validated and executing.
                self._in_flight.task.cancel()
                with contextlib.suppress(BaseException):
                    await self._in_flight.task
            self._in_flight = None

    async def _steps(self, progress: Progress) -> tuple[str, str]:
        """Plan, validate and execute steps until the episode ends; with ``[control] plan_ahead`` each step's
        planning overlaps the previous step's execution (``InFlight``)."""
        record, planner = self.record, self.config.planner
        max_steps = step_budget(planner, self.task.max_steps)
        index = -1
        while progress.planned < max_steps:
            index += 1
            if self.session.aborted:
                raise asyncio.CancelledError
            budget = self.config.control.max_cost_usd
            # Checked between steps, so every recorded step is whole (the one in flight is waited for).
            if budget is not None and record.cost_usd >= budget:
                spent = f"{record.cost_usd:.4f} USD spent in {len(record.steps)} steps"
                return await self._settled(
                    ("failed", f"cost budget of {budget:g} USD reached ([control] max_cost_usd): {spent}")
                )
            resynced, progress.resynced = progress.resynced, {}
            if progress.rest_since is not None:  # the world came to rest: re-register before planning on it
                synced = await self.session.resync(progress.state, progress.rest_since)
                progress.rest_since, progress.state, resynced = None, synced.state, synced.record
                if synced.halt:
                    return await self._settled(("failed", synced.halt))
                self._regrasp_tipped(progress, synced.record)
            uniform = record.variant == "vgtg"
            plan = schedule(planner, 0 if uniform else progress.stage_step)
            if progress.trust < plan.radius and not uniform:
                plan = replace(plan, radius=progress.trust)
            if progress.holds and planner.hold_widen > 1 and not uniform:
                # Every candidate of the last step moved away: the prior's cone held no good direction.
                theta = plan.theta * planner.hold_widen**progress.holds
                plan = replace(plan, theta=min(planner.theta0, theta))
            step = StepRecord(
                index=index,
                serial_index=index - self._skipped,
                stage=progress.stage,
                stage_name=self.task.stages[progress.stage].name,
                stage_step=progress.stage_step,
                count=plan.count,
                radius=plan.radius,
                # The cone actually sampled: without guidance (a stage's first step, after a barren step, AG-VGTG,
                # the PIVOT-style baseline's first draw) directions are uniform on the whole sphere.
                theta_deg=180.0
                if uniform or record.variant == "pivot" or progress.prior is None
                else math.degrees(plan.theta),
                version=progress.state.version,
                state=progress.state.model_dump(mode="json"),
                resync=resynced,
            )
            self.session.event("step_started", index, stage=progress.stage, version=progress.state.version)
            started = time.perf_counter()
            ahead = self._in_flight
            # A step planned ahead may be discarded, and nobody may answer a step (an outage): then what it drew from
            # the episode's RNG and the relation it learned must not count, so that the step planned in its place
            # draws and filters as that of a serial run in which everyone answered.
            drawn = (copy.deepcopy(self.rng.bit_generator.state), self._relation)
            try:
                outcome = await self._step(
                    step,
                    progress,
                    plan,
                    None if uniform else progress.prior,
                    functools.partial(self._settle, ahead) if ahead is not None else None,
                )
            except AGError:
                # Planned ahead on a state the robot never reached (the twin went back to where it is): the
                # error is this step's premise failing, not the episode's.
                if ahead is None or await self._settle(ahead):
                    raise
                outcome = Outcome("discarded")
            step.timings_ms["total_ms"] = (time.perf_counter() - started) * 1000
            if ahead is not None:  # at most one step ahead: the previous step settles before this one goes on
                proceed = await self._settle(ahead)
                self._in_flight = None
                self.session.finish(ahead.step)
                synced = ahead.resynced
                if synced is not None and proceed:
                    step.resync = synced.record  # the check this step validated after
                if not proceed:
                    self.rng.bit_generator.state, self._relation = drawn
                    self._skipped += 1
                    if synced is None:
                        why = f"which the robot did not reach ({ahead.step.outcome})"
                    else:
                        why = f"which re-registration corrected ({synced.halt or synced.record.get('corrections')})"
                    step.outcome = (
                        f"discarded: planned ahead on step {ahead.step.index}'s validated state, {why}"
                    )
                    self.session.add(step, final=True)
                    self.session.event("discarded", index, previous=ahead.step.index)
                    if (
                        synced is not None
                    ):  # the robot did what was validated; the twin's belief of the world moved
                        if synced.halt:
                            return "failed", synced.halt
                        progress.state, progress.resynced = synced.state, synced.record
                        self._regrasp_tipped(progress, synced.record)
                        continue
                    # Back to the bookkeeping before the previous step's expected outcome, and on with its real one.
                    progress = ahead.before
                    ended = await self._advance(progress, ahead.step, ahead.task.result(), ahead.plan)
                    if ended is not None:
                        return ended
                    continue
            if outcome.kind == "outage":
                # Not evidence about the scene: the next step plans as if this one never was, after the same check.
                self.rng.bit_generator.state, self._relation = drawn
                self._skipped += 1
                progress.resynced = progress.resynced or step.resync
            if outcome.pending is not None and not outcome.complete:
                # The robot executes this step while the next one is planned from its validated state.
                self._in_flight = InFlight(step, outcome.pending, copy.deepcopy(progress), plan)
                self.session.add(step, final=False)
            else:
                if outcome.pending is not None:  # the last step: its outcome is judged on what the robot did
                    outcome = await outcome.pending
                self.session.add(step, final=True)
            ended = await self._advance(progress, step, outcome, plan)
            if ended is not None:
                return await self._settled(ended)
        stage_name = self.task.stages[progress.stage].name
        return await self._settled(("failed", f"step limit of {max_steps} reached in stage {stage_name}"))

    async def _settle(self, ahead: InFlight) -> bool:
        """Wait for the step the robot is executing; whether the step planned on its validated state may go on: the
        robot reached that state and re-registration (``[twin] resync``) found nothing in the world to correct."""
        if ahead.settled is None:
            proceed = await ahead.executed()
            moved = ahead.task.result() if proceed else None
            if moved is not None and moved.state is not None and self.config.resync_enabled:
                ahead.resynced = await self.session.resync(moved.state, time.time())
                proceed = not ahead.resynced.halt and ahead.resynced.state.version == moved.state.version
            ahead.settled = proceed
        return ahead.settled

    async def _settled(self, ended: tuple[str, str]) -> tuple[str, str]:
        """The episode's end, after the robot finished a step still executing (a halt there is the end's cause)."""
        flight, self._in_flight = self._in_flight, None
        if flight is None:
            return ended
        executed = await flight.executed()
        self.session.finish(flight.step)
        if not executed and flight.task.result().kind == "halted":  # result() raises the execution's error
            return "failed", flight.step.outcome
        return ended

    async def _advance(
        self, progress: Progress, step: StepRecord, outcome: Outcome, plan: Schedule
    ) -> tuple[str, str] | None:
        """The loop's bookkeeping after a step: budgets, stage, trust region, guidance; the episode's end or None."""
        record, planner = self.record, self.config.planner
        if outcome.kind == "outage":
            # An outage (nobody answered: an evaluator API stalled, fusion restarting) is not evidence about the
            # scene: its steps count toward neither budget; the robot stands still while the loop waits up to
            # max_outage_s.
            now = time.monotonic()
            if progress.outage_since is None:
                progress.outage_since = now
                self.session.event("outage", step.index, reason=step.outcome)
                log.warning("episode %s: outage: %s", record.id, step.outcome)
            waited = now - progress.outage_since
            if waited > planner.max_outage_s:
                return "failed", (
                    f"an outage of {waited:.0f} s (over planner.max_outage_s = {planner.max_outage_s:.0f}): "
                    f"{step.outcome}"
                )
            progress.outage_steps += 1
            await asyncio.sleep(min(planner.barren_backoff_s * progress.outage_steps, 5.0))
            return None
        if progress.outage_since is not None:
            self.session.event(
                "outage_over", step.index, waited_s=round(time.monotonic() - progress.outage_since, 1)
            )
            progress.outage_since, progress.outage_steps = None, 0
        progress.planned += 1
        if outcome.kind == "barren":
            rules.after_barren(planner, progress)
            if planner.max_barren_steps and progress.barren >= planner.max_barren_steps:
                return "failed", f"{progress.barren} barren steps in a row: {step.outcome}"
            return None
        progress.barren = 0
        progress.active_views = step.active_views or progress.active_views
        progress.view_prior = [
            (int(v["view"]), float(v["rank_score"])) for v in step.views if v.get("rank_score") is not None
        ] or progress.view_prior
        if outcome.kind == "halted":
            return "failed", step.outcome
        if outcome.kind == "regressed" and outcome.regress_to is not None:
            back = outcome.regress_to
            progress.regressions[back] = progress.regressions.get(back, 0) + 1
            progress.stage, record.stage = back, back
            progress.stage_step, progress.prior, progress.trust, progress.holds = 0, None, math.inf, 0
            self.session.event("regressed", step.index, stage=back, times=progress.regressions[back])
            return None
        progress.holds = progress.holds + 1 if outcome.kind == "held" else 0
        if planner.hold_shrink < 1:
            # A trust region on the sampling radius: a held step (every candidate moved away from the goal)
            # halves it, a step that moved the robot lets it grow back toward the schedule's R.
            if outcome.kind == "held":
                progress.trust = max(
                    2 * planner.min_length, min(progress.trust, plan.radius) * planner.hold_shrink
                )
            elif outcome.kind == "moved":
                progress.trust = progress.trust / planner.hold_shrink
        progress.prior = outcome.prior
        if outcome.state is not None:
            progress.state = outcome.state
        if outcome.kind == "moved" and outcome.pending is None and self.config.resync_enabled:
            progress.rest_since = (
                time.time()
            )  # serially the robot is at rest now (planned ahead: ``_settle``)
        if outcome.complete:
            if not self.config.control.confirm_completion:
                return self._judge(step.index, step)  # the paper's loop: the episode ends on the signal
            return await self._confirm(progress, step)
        if outcome.transition:
            progress.stage = min(progress.stage + 1, len(self.task.stages) - 1)
            record.stage = progress.stage
            progress.stage_step, progress.prior, progress.trust = 0, None, math.inf
        else:
            progress.stage_step += 1
        return None

    def _regrasp_tipped(self, progress: Progress, resynced: dict[str, Any]) -> None:
        """A body the robot knocked over was re-registered where it lies: back to the stage that grasps it
        (``rules.regrasp_stage``), planned afresh there as after a stage transition."""
        back = rules.regrasp_stage(self.task, progress.stage, progress.state.attached, resynced)
        if back is None:
            return
        progress.stage, self.record.stage = back, back
        progress.stage_step, progress.prior, progress.trust = 0, None, math.inf
        tipped = [c["body"] for c in resynced.get("corrections", []) if c.get("tipped")]
        resynced["regrasp"] = {"bodies": tipped, "stage": back, "stage_name": self.task.stages[back].name}
        self.session.event("regrasp", None, bodies=tipped, stage=back)
        log.info("episode %s: %s knocked over, back to stage %d", self.record.id, ", ".join(tipped), back)

    async def _confirm(self, progress: Progress, step: StepRecord) -> tuple[str, str] | None:
        """The completion check (services/control/completion.py): the episode's end, or None to go on in the stage
        the evaluators named unfinished, planned afresh there as after a stage transition."""
        checked = await check_completion(
            self.session, step, progress.state, progress.stage, progress.active_views, progress.refusals
        )
        if checked.verdict == "halted":
            return "failed", checked.reason
        progress.state, progress.rest_since = checked.state, None  # re-registered just now (with resync)
        progress.resynced = step.confirmation.get("resync") or {}
        if checked.verdict != "refused" or checked.stage is None:
            return self._judge(step.index, step)
        progress.stage = checked.stage
        self.record.stage = checked.stage
        progress.stage_step, progress.prior, progress.trust = 0, None, math.inf
        step.outcome += (
            f"; the completion check refused it, back to stage {self.task.stages[checked.stage].name}"
        )
        self.session.save(step)
        log.info("episode %s: completion refused at step %d: %s", self.record.id, step.index, checked.reason)
        return None

    # ---------------------------------------------------------------------------------------------- step
    async def _filter(self, step: StepRecord, state: TwinState, proposals: list[Proposal]) -> list[Segment]:
        """The twin filters ``proposals`` with the orientation relation the evaluators last judged in this stage."""
        relation = self._relation[1] if self._relation and self._relation[0] == step.stage else None
        return await self.session.filter(step, state, proposals, relation)

    async def _decide(
        self,
        step: StepRecord,
        state: TwinState,
        segments: list[Segment],
        active_views: list[int],
        view_prior: list[tuple[int, float]],
    ) -> DecideReply:
        record = self.record
        stage_spec = self.task.stages[step.stage]
        axes = (
            [stage_spec.object] + ([stage_spec.target] if stage_spec.target else [])
            if stage_spec.orientation != "none"
            else []
        )
        t = time.perf_counter()
        try:
            decision: DecideReply = await self.session.bus.request_while_alive(
                self.fusion_key,
                keys.FUSION_DECIDE,
                DecideRequest(
                    episode_id=record.id,
                    step=step.index if step.serial_index is None else step.serial_index,
                    version=state.version,
                    variant=record.variant,
                    # The stages: what an earlier stage come undone is named from ([control] stage_regression).
                    task=self.task.context(
                        step.stage, self.session.scene, with_stages=self.config.control.stage_regression
                    ).model_copy(update={"instruction": record.instruction}),
                    segments=segments,
                    evaluators=record.evaluators,
                    active_views=active_views,
                    axes=axes,
                    view_prior=view_prior,
                    seed=record.seed,
                ),
                timeout=self.config.fusion.timeout_s,
                service="fusion",
                instance=self.config.fusion.instance,
            )
        except (NoResponder, RequestTimeout) as exc:  # fusion is gone or silent: nothing was decided
            step.timings_ms["decide_ms"] = (time.perf_counter() - t) * 1000
            raise _Outage(f"fusion did not answer: {exc}") from None
        step.timings_ms["decide_ms"] = (
            step.timings_ms.get("decide_ms", 0.0) + (time.perf_counter() - t) * 1000
        )
        t = time.perf_counter()
        rules.record_decision(step, decision, self.session.store)  # the step's images go to the store here
        add_ms(step, "store_ms", t)
        if decision.relation is not None:
            self._relation = (step.stage, decision.relation)
        self.session.event(
            "scores",
            step.index,
            scores={s.id: s.score for s in decision.scores},
            active_views=decision.active_views,
        )
        return decision

    async def _pivot_rounds(
        self, step: StepRecord, state: TwinState, plan: Schedule, origin: np.ndarray
    ) -> tuple[list[Segment], DecideReply | None]:
        """The PIVOT-style baseline's loop: one annotated view, the evaluators pick ids, a Gaussian is refit to the
        picked endpoints (with a floor on its spread) and resampled, for a few iterations; the last best pick is
        executed. Candidate generation, filtering, rendering and execution are the same as AntiGrounding's."""
        planner = self.config.planner
        constraint = self._constraint(step, state)
        t = time.perf_counter()
        proposals = self.sampler.propose(origin, plan, None, self.rng, constraint)
        add_ms(step, "propose_ms", t)
        segments: list[Segment] = []
        decision: DecideReply | None = None
        calls = tokens = 0
        for iteration in range(planner.pivot_iterations):
            segments = await self._filter(step, state, proposals)
            if not segments:
                return segments, None
            decision = await self._decide(step, state, segments, [], [])
            calls, tokens = calls + step.vlm_calls, tokens + step.tokens
            step.pivot.append(
                {
                    "iteration": iteration,
                    "candidates": len(segments),
                    "points": {s.id: s.score for s in decision.scores},
                }
            )
            if decision.chosen is None or iteration == planner.pivot_iterations - 1:
                break
            picked = [s for s in segments if any(c.id == s.id and c.score > 0 for c in decision.scores)]
            ends = np.array([s.waypoints[-1] for s in picked])
            mean = ends.mean(axis=0)
            spread = np.maximum(ends.std(axis=0), planner.pivot_min_std)
            proposals = self.sampler.gaussian(mean, spread, plan.count, self.rng, origin, constraint)
        step.vlm_calls, step.tokens = calls, tokens
        return segments, decision

    async def _step(
        self,
        step: StepRecord,
        progress: Progress,
        plan: Schedule,
        prior: DirectionalPrior | None,
        previous_executed: Callable[[], Awaitable[bool]] | None = None,
    ) -> Outcome:
        """One step up to its validated segment's execution: run (serial), or started (``pending``, plan-ahead).

        ``previous_executed``: plan-ahead, the previous step is still executing; awaited before this step validates
        (the twin is never more than one validated step ahead of the robot), and False discards this step.
        """
        record, planner = self.record, self.config.planner
        state, active_views, view_prior = progress.state, progress.active_views, progress.view_prior
        origin = np.array(state.tcp.position)
        try:
            if record.variant == "pivot":
                segments, pivot_decision = await self._pivot_rounds(step, state, plan, origin)
                if not segments or pivot_decision is None:  # no decision only comes with no segments
                    step.outcome = "no feasible candidate"
                    return Outcome("barren")
                decision = pivot_decision
            else:
                t = time.perf_counter()
                proposals = self.sampler.propose(origin, plan, prior, self.rng, self._constraint(step, state))
                add_ms(step, "propose_ms", t)
                segments = await self._filter(step, state, proposals)
                if not segments:
                    step.outcome = "no feasible candidate"
                    return Outcome("barren")
                decision = await self._decide(step, state, segments, active_views, view_prior)
        except _Outage as exc:
            step.outcome = f"outage: {exc}"
            return Outcome("outage")
        if decision.chosen is None:
            if not any(e.answered for e in decision.evaluators):
                step.outcome = f"outage: no evaluator answered: {decision.reason}"
                return Outcome("outage")
            step.outcome = f"no decision: {decision.reason}"  # they answered, but nothing usable
            return Outcome("barren")
        chosen = next(s for s in segments if s.id == decision.chosen)
        self.session.event(
            "chosen", step.index, id=decision.chosen, score=step.chosen_score, signals=step.signals
        )
        scores = {s.id: s.score for s in decision.scores}
        back = decision.signals.regress_to
        if self.config.control.stage_regression and back is not None and back < step.stage:
            # The stage's premise no longer holds (a held object dropped, a placed one knocked off): nothing moves,
            # the loop goes back to the stage the evaluators name.
            times = progress.regressions.get(back, 0) + 1
            step.outcome = (
                f"stage regressed: the evaluators see stage {self.task.stages[back].name}'s result undone, back "
                f"to it (time {times} for that stage)"
            )
            return Outcome("regressed", regress_to=back)
        next_prior = rules.next_prior(planner, step, origin, segments, scores)
        held = rules.hold_reason(planner, record.variant, decision, progress.holds)
        if held is not None:
            step.outcome = held
            return Outcome("held", prior=next_prior)
        if previous_executed is not None:
            t = time.perf_counter()
            executed = await previous_executed()
            step.timings_ms["wait_ms"] = (time.perf_counter() - t) * 1000
            if not executed:
                return Outcome("discarded")

        validation = await validate(self.session, step, state, chosen, decision.signals.gripper)
        if not validation.ok or validation.validated is None:
            step.outcome = f"validation rejected T{chosen.id}: {validation.reason}"
            # Planning resumes from the pre-validation state; guidance keeps the scores but avoids the rejected path
            # (``[planner] rejection_penalty``; off: the paper's prior from the scores as they were).
            retry = rules.retry_prior(
                planner, step, origin, segments, scores, chosen, planner.rejection_penalty
            )
            return Outcome("rejected", prior=retry)

        # Committed before the robot moves: a crash after this line never loses a step that moved the robot.
        step.outcome = f"validated T{chosen.id}, executing"
        self.session.save(step)
        execution = self._execute(
            step, state, chosen, validation, decision, segments, scores, origin, next_prior
        )
        if not self.config.control.plan_ahead:
            return await execution
        expected = rules.moved(planner, validation, decision, next_prior)
        expected.pending = asyncio.create_task(execution, name=f"execute-{record.id}-{step.index}")
        return expected

    async def _execute(
        self,
        step: StepRecord,
        state: TwinState,
        chosen: Segment,
        validation: ValidateReply,
        decision: DecideReply,
        segments: list[Segment],
        scores: dict[int, float],
        origin: np.ndarray,
        next_prior: DirectionalPrior,
    ) -> Outcome:
        """The executor runs exactly the validated segment; what the robot did decides the step's outcome."""
        executed = await execute(self.session, step, state, validation, f"T{chosen.id}")
        if executed.kind == "refused":
            # Nothing moved: plan again from where the robot is (away from that path with rejection_penalty).
            planner = self.config.planner
            retry = rules.retry_prior(
                planner, step, origin, segments, scores, chosen, planner.rejection_penalty
            )
            return Outcome("rejected", prior=retry)
        if executed.kind == "halted":
            return Outcome("halted")
        if executed.kind == "missed":  # the stage goes on from the re-registered state, no transition
            return Outcome("missed", state=executed.state, prior=next_prior)
        signals = decision.signals
        step.outcome = f"executed T{chosen.id}" + (
            f", gripper {signals.gripper}" if signals.gripper != "none" else ""
        )
        if validation.grasped:
            step.outcome += f" (grasped {validation.grasped})"
        if validation.released:
            step.outcome += f" (released {validation.released})"
        return rules.moved(self.config.planner, validation, decision, next_prior)

    def _constraint(self, step: StepRecord, state: TwinState) -> MotionConstraint | None:
        """The stage's motion constraint for the sampler (``[planner] constrained_proposals``), or None."""
        if not self.config.planner.constrained_proposals or self.session.scene is None:
            return None
        return motion_constraint(self.task, step.stage, self.session.scene, state)
