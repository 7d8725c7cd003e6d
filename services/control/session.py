"""What every step of an episode needs, whichever loop plans it: the seam between the loops and the services.

An episode is driven by one of two loops, the planner's (``services/control/episode.py``: the paper's sampling,
fusion and stage logic) or an external VLA policy's (``services/control/policy_loop.py``). Both run their steps
through the same safety path (``services/control/execution.py``) and keep the same record. ``EpisodeSession`` is
what they share, and all they share: the bus and the keys of this cell's twin and executor, the validated config,
the episode's record and store, its task, the events it publishes, the world state the executor last reported, and
the twin requests both loops make (the reset and begin, the filter). It knows no loop: the loops and the execution
functions import it, never the reverse, so the three stay one-way.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from services.control.records import CandidateRecord, EpisodeRecord, StepRecord
from services.control.resync import ResyncOutcome, resync
from services.control.store import EpisodeStore
from shared import keys, tasks
from shared.bus import Bus
from shared.errors import AGError
from shared.messages import (
    AbortRequest,
    BeginRequest,
    EpisodeEvent,
    FilterReply,
    FilterRequest,
    OrientationRelation,
    Proposal,
    ResetRequest,
    SceneSpec,
    Segment,
    TwinState,
)
from shared.settings.project import ProjectConfig

log = logging.getLogger("ag.control")


def add_ms(step: StepRecord, key: str, since: float) -> None:
    """Add the milliseconds since ``since`` (``time.perf_counter()``) to the step's ``timings_ms[key]``."""
    step.timings_ms[key] = step.timings_ms.get(key, 0.0) + (time.perf_counter() - since) * 1000


class EpisodeSession:
    """One episode's services, record, store and events; the step bookkeeping both loops share."""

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
        self._on_event = on_event
        self._on_step = on_step
        self._seq = 0
        self._aborted: str | None = None
        self.scene: SceneSpec | None = None  # the twin's scene of this episode, from its reset
        # The seq of the simulated world's state the executor last reported (begin, every segment; None: no
        # simulated world): the state a re-registration looks at (``ResyncRequest.world_seq``).
        self.world_seq: int | None = None
        # The bodies the executor measured the robot touching since the last re-registration (the sim world): the
        # twin takes one of them where it is seen even past its safety bound (knocked over by the robot).
        self.touched: set[str] = set()

    def twin_key(self, endpoint: keys.Endpoint[Any, Any]) -> str:
        """The key of ``endpoint`` on this cell's twin."""
        return endpoint.key(self.config.cell, self.config.twin.instance)

    def exec_key(self, endpoint: keys.Endpoint[Any, Any]) -> str:
        """The key of ``endpoint`` on this cell's executor."""
        return endpoint.key(self.config.cell, self.config.executor.instance)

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

    @property
    def aborted(self) -> bool:
        return self._aborted is not None

    @property
    def abort_reason(self) -> str | None:
        return self._aborted

    # ---------------------------------------------------------------------------------------------- steps
    def add(self, step: StepRecord, final: bool) -> None:
        """A step joins the record (saved; its costs counted); ``final``: it will not change any more. A step not
        final is executing: it was saved before the robot moved and is saved again when that ends (``finish``), so
        it is not written a third time here."""
        record = self.record
        record.steps.append(step)
        if final:
            self.save(step)
        record.vlm_calls += step.vlm_calls
        record.tokens += step.tokens
        record.cost_usd += sum(float(e.get("cost_usd", 0.0)) for e in step.evaluators)
        if final:
            self._on_step(step)

    def finish(self, step: StepRecord) -> None:
        """A planned-ahead step's execution ended: its record is final."""
        self.save(step)
        self._on_step(step)

    def save(self, step: StepRecord) -> None:
        """Write the step to the store; ``timings_ms["store_ms"]`` adds up its writes (a write cannot count itself in
        what it writes: the step's last write is in its record only where a later one follows, as in plan-ahead)."""
        t = time.perf_counter()
        self.store.save_step(self.record.id, step)
        add_ms(step, "store_ms", t)

    # ------------------------------------------------------------------------------------ twin and executor
    async def resync(
        self, state: TwinState, after: float, gripper_empty: bool = False, exact: bool = False
    ) -> ResyncOutcome:
        """Re-register from what perception saw after ``after`` of the world state the executor last reported
        (services/control/resync.py), with the bodies it touched since the last time; ``exact``: every consistent
        observation moves its body, however small the difference."""
        synced = await resync(
            self.bus,
            self.config,
            self.record.id,
            state,
            after,
            self.world_seq,
            gripper_empty=gripper_empty,
            touched=sorted(self.touched),
            exact=exact,
        )
        if not synced.halt:
            self.touched.clear()
        return synced

    async def begin(self) -> TwinState:
        """Reset the twin to the episode's task and seed and open the executor with the reset grant."""
        record = self.record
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
        self.world_seq = begin.world_seq
        record.scene = reset.scene.model_dump(mode="json")
        self.scene = reset.scene
        return reset.state

    async def filter(
        self,
        step: StepRecord,
        state: TwinState,
        proposals: list[Proposal],
        relation: OrientationRelation | None = None,
    ) -> list[Segment]:
        """Ask the twin to filter ``proposals``; record every candidate with its reason; return the feasible set.

        ``relation``: the orientation relation the evaluators last judged in this stage (the planner's loop), which
        the twin turns into the TCP's orientation target. The held object's rigid transfer (Eq. 4) applies except in
        AG-RCRM; a policy's actions carry their own orientation, which the twin takes over the stage's target.
        """
        record = self.record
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
        add_ms(step, "filter_ms", t)
        step.timings_ms["filter.twin_ms"] = step.timings_ms.get("filter.twin_ms", 0.0) + filtered.elapsed_ms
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

    async def stop_robot(self, status: str, reason: str) -> tuple[str, str]:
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
