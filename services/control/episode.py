"""The receding-horizon episode loop (paper §III, DESIGN.md §1), run by control against the other services.

Per step: sample proposals (score-guided prior, N/R/θ schedule) -> the twin filters whole segments -> fusion renders,
asks every evaluator and fuses (Eq. 1-3, 5) -> the twin validates the chosen segment with physics (rollback on
failure) -> the step is committed to the store -> the executor executes exactly the validated waypoints and gripper
command -> signals advance the stage or end the episode. Every request crosses Zenoh with an explicit deadline.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from services.config import ProjectConfig
from services.control.planner import (
    DirectionalPrior,
    MotionConstraint,
    ProposalSampler,
    Schedule,
    motion_constraint,
    schedule,
)
from services.control.records import CandidateRecord, EpisodeRecord, StepRecord
from services.control.store import EpisodeStore
from shared import keys, tasks
from shared.bus import Bus
from shared.errors import AGError
from shared.messages import (
    LAYOUT_VIEW,
    AbortRequest,
    BeginRequest,
    DecideReply,
    DecideRequest,
    EpisodeEvent,
    ExecuteRequest,
    FilterReply,
    FilterRequest,
    JudgedBy,
    OrientationRelation,
    Proposal,
    ResetRequest,
    SceneSpec,
    Segment,
    TwinState,
    ValidateReply,
    ValidateRequest,
)

log = logging.getLogger("ag.control")


@dataclass
class _Outcome:
    kind: str  # barren | held | rejected | moved | halted
    # A barren step caused by services (no evaluator answered) waits before the next; "nothing feasible" is the
    # twin's answer about the geometry, and the next step's new sample needs no wait.
    backoff: bool = False
    state: TwinState | None = None
    prior: DirectionalPrior | None = None
    transition: bool = False
    complete: bool = False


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
        self.bus = bus
        self.config = config
        self.store = store
        self.record = record
        self.task = tasks.load_task(record.task)
        self.sampler = ProposalSampler(config.planner)
        self.rng = np.random.default_rng(record.seed)
        self._on_event = on_event
        self._on_step = on_step
        self._seq = 0
        self._aborted: str | None = None
        # The orientation relation the evaluators last judged, and for which stage: the next filter of that stage
        # turns it into the TCP's orientation target (paper §III-C; a stage transition makes it stale).
        self._relation: tuple[int, OrientationRelation] | None = None
        self._scene: SceneSpec | None = None  # the twin's scene of this episode, from its reset
        self._holds = 0  # consecutive held steps (``[planner] hold_alignment``)
        cell = config.cell
        self.twin_key = lambda ep: ep.key(cell, config.twin.instance)
        self.exec_key = lambda ep: ep.key(cell, config.executor.instance)
        self.fusion_key = keys.FUSION_DECIDE.key(cell, config.fusion.instance)

    # --------------------------------------------------------------------------------------------- events
    def event(self, kind: str, step: int | None = None, **data: Any) -> None:
        self._seq += 1
        message = EpisodeEvent(
            episode_id=self.record.id, seq=self._seq, kind=kind, step=step, time=time.time(), data=data
        )
        try:
            self.bus.publish_raw(keys.episode_event_key(self.config.cell, self.record.id), message)
        except Exception as exc:  # events are best effort; the store is the record
            log.debug("event publish failed: %s", exc)
        self._on_event(message)

    def abort(self, reason: str) -> None:
        self._aborted = reason

    # ----------------------------------------------------------------------------------------------- run
    async def run(self) -> EpisodeRecord:
        record = self.record
        record.status = "running"
        self.store.save_episode(record)
        self.event("started", task=record.task, variant=record.variant, seed=record.seed)
        try:
            status, reason = await self._loop()
        except asyncio.CancelledError:
            status, reason = "aborted", self._aborted or "cancelled"
            status, reason = await self._stop_robot(status, reason)
        except AGError as exc:
            status, reason = "failed", f"{type(exc).__name__}: {exc.message}"
            status, reason = await self._stop_robot(status, reason)
        except Exception as exc:  # a bug must still end the episode cleanly and stop the robot
            log.exception("episode %s crashed", record.id)
            status, reason = "failed", f"internal error: {type(exc).__name__}: {exc}"
            status, reason = await self._stop_robot(status, reason)
        record.status = status  # type: ignore[assignment]
        record.reason = reason
        if record.judged_by is None:
            record.judged_by = self._judge_of_world()
        record.finished_at = time.time()
        self.store.save_episode(record)
        self.event("finished", status=status, reason=reason, steps=len(record.steps))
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

    async def _stop_robot(self, status: str, reason: str) -> tuple[str, str]:
        """Stop the robot for an episode that ends early; a stop that did not take fails the episode, saying so."""
        timeout = self.config.executor.stop_timeout_s + 5.0
        try:
            reply = await self.bus.request(
                self.exec_key(keys.EXEC_ABORT),
                keys.EXEC_ABORT,
                AbortRequest(episode_id=self.record.id, reason=reason),
                timeout=timeout,
            )
        except AGError as exc:
            # The executor halts by itself when this control service's liveliness token goes; here it is alive
            # but did not answer: say so loudly, the episode cannot be called stopped.
            log.error("could not reach the executor to stop episode %s: %s", self.record.id, exc)
            return "failed", f"{reason}; the stop did not reach the executor: {exc}"
        if reply.faulted:
            log.error(
                "episode %s: the stop did not take, the executor is faulted: %s",
                self.record.id,
                reply.faulted,
            )
            return "failed", f"{reason}; the executor is faulted: {reply.faulted}"
        return status, reason

    async def _loop(self) -> tuple[str, str]:
        record, planner = self.record, self.config.planner
        reset = await self.bus.request(
            self.twin_key(keys.TWIN_RESET),
            keys.TWIN_RESET,
            ResetRequest(episode_id=record.id, task=record.task, seed=record.seed),
            timeout=self.config.control.twin_timeout_s,
        )
        begin = await self.bus.request(
            self.exec_key(keys.EXEC_BEGIN),
            keys.EXEC_BEGIN,
            BeginRequest(grant=reset.grant, scene=reset.scene, backend=record.backend),
            timeout=self.config.control.executor_timeout_s,
        )
        record.backend = begin.backend
        record.scene = reset.scene.model_dump(mode="json")
        self._scene = reset.scene
        state = reset.state
        stage, stage_step, barren = 0, 0, 0
        trust = math.inf  # the held-step trust region on R (``[planner] hold_shrink``)
        prior: DirectionalPrior | None = None
        active_views: list[int] = []
        view_prior: list[tuple[int, float]] = []
        max_steps = min(self.task.max_steps, planner.max_steps)
        for index in range(max_steps):
            if self._aborted:
                raise asyncio.CancelledError
            uniform = record.variant == "vgtg"
            plan = schedule(planner, 0 if uniform else stage_step)
            if trust < plan.radius and not uniform:
                plan = replace(plan, radius=trust)
            if self._holds and planner.hold_widen > 1 and not uniform:
                # Every candidate of the last step moved away: the prior's cone held no good direction.
                theta = plan.theta * planner.hold_widen**self._holds
                plan = replace(plan, theta=min(planner.theta0, theta))
            step = StepRecord(
                index=index,
                stage=stage,
                stage_name=self.task.stages[stage].name,
                stage_step=stage_step,
                count=plan.count,
                radius=plan.radius,
                theta_deg=math.degrees(plan.theta),
                version=state.version,
                state=state.model_dump(mode="json"),
            )
            self.event("step_started", index, stage=stage, version=state.version)
            started = time.perf_counter()
            outcome = await self._step(
                step, state, plan, None if uniform else prior, active_views, view_prior
            )
            step.timings_ms["total_ms"] = (time.perf_counter() - started) * 1000
            record.steps.append(step)
            self.store.save_step(record.id, step)
            self._on_step(step)
            record.vlm_calls += step.vlm_calls
            record.tokens += step.tokens
            record.cost_usd += sum(float(e.get("cost_usd", 0.0)) for e in step.evaluators)
            if outcome.kind == "barren":
                barren += 1
                if planner.barren_reset:
                    prior, stage_step = None, 0  # fall back to the stage's initial R and θ, no guidance
                else:
                    stage_step += 1
                if barren >= planner.max_barren_steps:
                    return "failed", f"{barren} barren steps in a row: {step.outcome}"
                if outcome.backoff:
                    # A service that is restarting (an evaluator, a render worker) would have the whole barren
                    # budget spent in a second by retrying at once.
                    await asyncio.sleep(min(planner.barren_backoff_s * barren, 5.0))
                continue
            barren = 0
            active_views = step.active_views or active_views
            view_prior = [
                (int(v["view"]), float(v["rank_score"]))
                for v in step.views
                if v.get("rank_score") is not None
            ] or view_prior
            if outcome.kind == "halted":
                return "failed", step.outcome
            self._holds = self._holds + 1 if outcome.kind == "held" else 0
            if planner.hold_shrink < 1:
                # A trust region on the sampling radius: a held step (every candidate moved away from the goal)
                # halves it, a step that moved the robot lets it grow back toward the schedule's R.
                if outcome.kind == "held":
                    trust = max(2 * planner.min_length, min(trust, plan.radius) * planner.hold_shrink)
                elif outcome.kind == "moved":
                    trust = trust / planner.hold_shrink
            prior = outcome.prior
            if outcome.state is not None:
                state = outcome.state
            if outcome.complete:
                return self._judge(index, step)
            if outcome.transition:
                stage = min(stage + 1, len(self.task.stages) - 1)
                record.stage = stage
                stage_step, prior, trust = 0, None, math.inf
            else:
                stage_step += 1
        return "failed", f"step limit of {max_steps} reached in stage {self.task.stages[stage].name}"

    # ---------------------------------------------------------------------------------------------- step
    async def _filter(self, step: StepRecord, state: TwinState, proposals: list[Proposal]) -> list[Segment]:
        """Ask the twin to filter ``proposals``; record every candidate with its reason; return the feasible set."""
        record = self.record
        relation = self._relation[1] if self._relation and self._relation[0] == step.stage else None
        step.relation = None if relation is None else relation.model_dump()
        t = time.perf_counter()
        filtered: FilterReply = await self.bus.request(
            self.twin_key(keys.TWIN_FILTER),
            keys.TWIN_FILTER,
            FilterRequest(
                episode_id=record.id,
                version=state.version,
                stage=step.stage,
                proposals=proposals,
                rigid_transfer=record.variant != "rcrm",  # AG-RCRM: no Eq. 4 transfer of the held object
                relation=relation,
            ),
            timeout=self.config.control.twin_timeout_s,
        )
        step.timings_ms["filter_ms"] = (
            step.timings_ms.get("filter_ms", 0.0) + (time.perf_counter() - t) * 1000
        )
        step.orientation_target = filtered.orientation_target
        targets = {p.id: p.target for p in proposals}
        segments: list[Segment] = []
        step.candidates = []
        for outcome in filtered.outcomes:
            candidate = CandidateRecord(
                id=outcome.id, target=targets[outcome.id], status=outcome.status, reason=outcome.reason
            )
            if outcome.segment is not None:
                segments.append(outcome.segment)
                candidate.waypoints = len(outcome.segment.waypoints)
                candidate.endpoint = tuple(float(x) for x in outcome.segment.waypoints[-1])
            step.candidates.append(candidate)
        step.feasible = len(segments)
        step.segments = [s.model_dump(mode="json") for s in segments]
        self.event("candidates", step.index, feasible=step.feasible, proposed=len(proposals))
        return segments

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
        decision: DecideReply = await self.bus.request(
            self.fusion_key,
            keys.FUSION_DECIDE,
            DecideRequest(
                episode_id=record.id,
                step=step.index,
                version=state.version,
                variant=record.variant,
                task=self.task.context(step.stage, self._scene).model_copy(
                    update={"instruction": record.instruction}
                ),
                segments=segments,
                evaluators=record.evaluators,
                active_views=active_views,
                axes=axes,
                view_prior=view_prior,
                seed=record.seed,
            ),
            timeout=self.config.fusion.timeout_s,
        )
        step.timings_ms["decide_ms"] = (
            step.timings_ms.get("decide_ms", 0.0) + (time.perf_counter() - t) * 1000
        )
        self._record_decision(step, decision)
        if decision.relation is not None:
            self._relation = (step.stage, decision.relation)
        self.event(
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
        proposals = self.sampler.propose(origin, plan, None, self.rng, constraint)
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
        state: TwinState,
        plan: Schedule,
        prior: DirectionalPrior | None,
        active_views: list[int],
        view_prior: list[tuple[int, float]],
    ) -> _Outcome:
        record = self.record
        origin = np.array(state.tcp.position)
        if record.variant == "pivot":
            segments, pivot_decision = await self._pivot_rounds(step, state, plan, origin)
            if not segments or pivot_decision is None:  # no decision only comes with no segments
                step.outcome = "no feasible candidate"
                return _Outcome("barren")
            decision = pivot_decision
        else:
            proposals = self.sampler.propose(origin, plan, prior, self.rng, self._constraint(step, state))
            segments = await self._filter(step, state, proposals)
            if not segments:
                step.outcome = "no feasible candidate"
                return _Outcome("barren")
            decision = await self._decide(step, state, segments, active_views, view_prior)
        if decision.chosen is None:
            step.outcome = f"no decision: {decision.reason}"
            return _Outcome("barren", backoff=True)
        chosen = next(s for s in segments if s.id == decision.chosen)
        self.event("chosen", step.index, id=decision.chosen, score=step.chosen_score, signals=step.signals)
        scores = {s.id: s.score for s in decision.scores}
        rule = self.config.planner.prior
        next_prior = DirectionalPrior.from_scores(
            origin, [s.waypoints[-1] for s in segments], [scores.get(s.id, 0.0) for s in segments], rule
        )
        held = self._hold(decision)
        if held is not None:
            step.outcome = held
            return _Outcome("held", prior=next_prior)

        t = time.perf_counter()
        validation: ValidateReply = await self.bus.request(
            self.twin_key(keys.TWIN_VALIDATE),
            keys.TWIN_VALIDATE,
            ValidateRequest(
                episode_id=record.id, version=state.version, segment=chosen, gripper=decision.signals.gripper
            ),
            timeout=self.config.control.twin_timeout_s,
        )
        step.timings_ms["validate_ms"] = (time.perf_counter() - t) * 1000
        step.validation = {
            "ok": validation.ok,
            "reason": validation.reason,
            "grasped": validation.grasped,
            "released": validation.released,
            "task_success": validation.task_success,
        }
        if not validation.ok or validation.validated is None:
            step.outcome = f"validation rejected T{chosen.id}: {validation.reason}"
            # Planning resumes from the pre-validation state; guidance keeps the scores but avoids the rejected path.
            penalty = (
                self.config.planner.rejection_penalty
            )  # off: the paper's prior from the scores as they were
            penalised = [
                scores.get(s.id, 0.0) if s.id != chosen.id or not penalty else min(scores.values()) - 1.0
                for s in segments
            ]
            retry_prior = DirectionalPrior.from_scores(
                origin, [s.waypoints[-1] for s in segments], penalised, rule
            )
            return _Outcome("rejected", prior=retry_prior)

        # Committed before the robot moves: a crash after this line never loses a step that moved the robot.
        step.outcome = f"validated T{chosen.id}, executing"
        self.store.save_step(record.id, step)
        t = time.perf_counter()
        executed = await self.bus.request(
            self.exec_key(keys.EXEC_EXECUTE),
            keys.EXEC_EXECUTE,
            ExecuteRequest(validated=validation.validated, predicted=validation.state),
            timeout=self.config.control.executor_timeout_s,
        )
        step.timings_ms["execute_ms"] = (time.perf_counter() - t) * 1000
        step.execution = {
            "ok": executed.ok,
            "reason": executed.reason,
            "backend": executed.backend,
            "divergence_tcp_m": executed.divergence.tcp_m,
            "divergence_objects_m": executed.divergence.objects_m,
            "task_success": executed.task_success,
            "task_detail": executed.task_detail,
        }
        self.event("executed", step.index, ok=executed.ok, divergence_tcp_m=executed.divergence.tcp_m)
        if not executed.ok:
            step.outcome = f"executor stopped the episode: {executed.reason}"
            return _Outcome("halted")

        signals = decision.signals
        transition = signals.stage_transition
        gate = self.config.planner.transition_gate  # off: the paper's text, the signal always takes effect
        if gate and transition and signals.gripper == "close" and validation.grasped is None:
            transition = False  # the evaluators expected a grasp that did not happen: stay in the stage
        if gate and transition and signals.gripper == "open" and validation.released is None:
            transition = False
        step.outcome = f"executed T{chosen.id}" + (
            f", gripper {signals.gripper}" if signals.gripper != "none" else ""
        )
        if validation.grasped:
            step.outcome += f" (grasped {validation.grasped})"
        if validation.released:
            step.outcome += f" (released {validation.released})"
        return _Outcome(
            "moved",
            state=validation.state,
            prior=next_prior,
            transition=transition,
            complete=signals.task_complete,
        )

    def _constraint(self, step: StepRecord, state: TwinState) -> MotionConstraint | None:
        """The stage's motion constraint for the sampler (``[planner] constrained_proposals``), or None."""
        if not self.config.planner.constrained_proposals or self._scene is None:
            return None
        return motion_constraint(self.task, step.stage, self._scene, state)

    def _hold(self, decision: DecideReply) -> str | None:
        """Why the chosen candidate is not executed (``[planner] hold_alignment``), or None when it proceeds.

        The evaluators judged every candidate's task alignment; when even the chosen one moves away from the stage
        goal, executing it would cost a step to undo. Holding keeps the state and samples again, guided by the
        scores. After ``max_holds`` held steps in a row the best candidate proceeds (the evaluators may be wrong).
        """
        planner = self.config.planner
        if planner.hold_alignment <= 0 or self.record.variant == "pivot" or self._holds >= planner.max_holds:
            return None
        signals = decision.signals
        if signals.gripper != "none" or signals.stage_transition or signals.task_complete:
            return None  # the evaluators expect the chosen motion to act there: it proceeds
        chosen = next((s for s in decision.scores if s.id == decision.chosen), None)
        if chosen is None or chosen.criteria is None or chosen.criteria[1] >= planner.hold_alignment:
            return None
        return (
            f"held: the best candidate T{chosen.id} has task alignment {chosen.criteria[1]:.1f} < "
            f"{planner.hold_alignment:g}: no candidate advances the stage"
        )

    def _record_decision(self, step: StepRecord, decision: DecideReply) -> None:
        scores = {s.id: s.score for s in decision.scores}
        for candidate in step.candidates:
            candidate.score = scores.get(candidate.id)
        step.chosen = decision.chosen
        step.chosen_score = scores.get(decision.chosen) if decision.chosen is not None else None
        step.active_views = decision.active_views
        step.replacements = decision.replacements
        step.views = [v.model_dump() for v in decision.views]
        step.evaluators = [e.model_dump() for e in decision.evaluators]
        step.assessments = [a.model_dump(mode="json") for a in decision.assessments]
        step.signals = decision.signals.model_dump()
        if decision.relation is not None:
            step.signals["relation"] = decision.relation.model_dump()
        step.vlm_calls = sum(e.calls for e in decision.evaluators)
        step.speculation, step.rounds = decision.speculation, decision.rounds
        step.speculative_calls = decision.speculative_calls
        step.tokens = sum(e.prompt_tokens + e.completion_tokens for e in decision.evaluators)
        for name, value in decision.timings_ms.items():
            step.timings_ms[f"decide.{name}"] = value
        step.images = {
            ("layout" if image.view == LAYOUT_VIEW else str(image.view)): self.store.put_image(image.png)
            for image in decision.images
        }
