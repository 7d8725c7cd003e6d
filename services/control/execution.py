"""Validating and executing a segment, for both loops (the planner's and a VLA policy's), and undoing a refused one.

The executor runs exactly the waypoints and gripper command the twin's grant names. When it refuses a segment before
anything moved (``MotionRefused``: the workspace box, a limit, the robot's own checks) the twin, which committed the
segment at validation, goes back to the state the robot is in (``rollback``), and the caller plans again from there.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Literal

from services.control.records import StepRecord
from services.control.session import EpisodeSession
from shared import keys
from shared.errors import AGError, MotionRefused, RemoteError, StateError
from shared.messages import (
    ExecuteRequest,
    Gripper,
    RollbackRequest,
    Segment,
    TwinState,
    ValidateReply,
    ValidateRequest,
)

log = logging.getLogger("ag.control")


async def validate(
    session: EpisodeSession, step: StepRecord, state: TwinState, segment: Segment, gripper: Gripper
) -> ValidateReply:
    """The twin validates ``segment`` from ``state`` with physics; the step records how long and what it found."""
    t = time.perf_counter()
    validation: ValidateReply = await session.bus.request(
        session.twin_key(keys.TWIN_VALIDATE),
        keys.TWIN_VALIDATE,
        ValidateRequest(
            episode_id=session.record.id, version=state.version, segment=segment, gripper=gripper
        ),
        timeout=session.config.control.twin_timeout_s,
    )
    step.timings_ms["validate_ms"] = (time.perf_counter() - t) * 1000
    step.timings_ms["validate.twin_ms"] = validation.elapsed_ms  # the twin's physics; the rest is the hop
    step.validation = {
        "ok": validation.ok,
        "reason": validation.reason,
        "grasped": validation.grasped,
        "released": validation.released,
        "task_success": validation.task_success,
    }
    return validation


@dataclass(frozen=True)
class Executed:
    """What the robot did with a validated segment.

    ``moved``: it reached the validated state; ``refused``: the executor refused it before anything moved and the twin
    is back at the state planned from; ``halted``: the executor stopped the episode; ``missed``: the grasp closed on
    nothing (``[executor] missed_grasp = "retry"``), the twin let go of the body and re-registered it: ``state``.
    """

    kind: Literal["moved", "refused", "halted", "missed"]
    state: TwinState | None = None


async def execute(
    session: EpisodeSession, step: StepRecord, state: TwinState, validation: ValidateReply, label: str
) -> Executed:
    """The executor runs exactly the validated segment (the step was saved as executing before); any executor
    error but a refusal propagates, the twin restored first."""
    if validation.validated is None:
        raise StateError(f"step {step.index}: {label} has no validation grant to execute")
    t = time.perf_counter()
    try:
        executed = await session.bus.request(
            session.exec_key(keys.EXEC_EXECUTE),
            keys.EXEC_EXECUTE,
            ExecuteRequest(validated=validation.validated, predicted=validation.state),
            timeout=session.config.control.executor_timeout_s,
        )
    except RemoteError as exc:
        # The executor answers an error only where it did not run the segment: the twin goes back with the robot.
        step.timings_ms["execute_ms"] = (time.perf_counter() - t) * 1000
        restored = await roll_back(session, state, validation.state, exc)
        step.execution = {
            "ok": False,
            "reason": exc.remote_message,
            "code": exc.code,
            "twin_restored": restored,
        }
        if exc.code == MotionRefused.code and restored:
            step.outcome = (
                f"executor refused {label}: {exc.remote_message}; the twin is back at v{state.version}"
            )
            return Executed("refused")
        raise
    step.timings_ms["execute_ms"] = (time.perf_counter() - t) * 1000
    step.timings_ms["execute.executor_ms"] = executed.elapsed_ms  # the executor's own time (its physics)
    # The world state the robot is in now: what the re-registration after this segment looks at, and what it touched.
    session.world_seq = executed.world_seq
    session.touched.update(executed.touched)
    step.execution = {
        "ok": executed.ok,
        "reason": executed.reason,
        "backend": executed.backend,
        "divergence_tcp_m": executed.divergence.tcp_m,
        "divergence_objects_m": executed.divergence.objects_m,
        "task_success": executed.task_success,
        "task_detail": executed.task_detail,
        # Where the robot ended and the time law it ran on: what ag export --lerobot samples frames along.
        "tcp": list(executed.tcp.position),
        "joints": executed.joints,
        "timing": None if executed.timing is None else executed.timing.model_dump(mode="json"),
        "touched": executed.touched,
    }
    session.event("executed", step.index, ok=executed.ok, divergence_tcp_m=executed.divergence.tcp_m)
    if executed.missed_grasp:
        # The robot is where the twin predicted, its jaw closed on nothing: the twin lets go of the body and places
        # it where perception sees it (or, unseen, the episode halts), and the stage plans again from there.
        synced = await session.resync(validation.state, time.time(), gripper_empty=True)
        step.execution["missed_grasp"] = True
        step.execution["let_go"] = synced.record
        if synced.halt:
            step.outcome = f"executor: {executed.reason}; {synced.halt}"
            return Executed("halted")
        step.outcome = f"executed {label}: {executed.reason}; the twin let go of it and re-registered"
        return Executed("missed", state=synced.state)
    if not executed.ok:
        step.outcome = f"executor stopped the episode: {executed.reason}"
        return Executed("halted")
    return Executed("moved")


async def roll_back(
    session: EpisodeSession, before: TwinState, committed: TwinState, cause: RemoteError
) -> bool:
    """Return the twin from ``committed`` to ``before`` (the executor did not run that segment); False when the twin
    cannot (then the episode ends with the reason)."""
    try:
        await session.bus.request(
            session.twin_key(keys.TWIN_ROLLBACK),
            keys.TWIN_ROLLBACK,
            RollbackRequest(
                episode_id=session.record.id,
                from_version=committed.version,
                to_version=before.version,
                reason=f"the executor refused the segment: {cause.remote_message}",
            ),
            timeout=session.config.control.twin_timeout_s,
        )
    except AGError as exc:
        log.error("episode %s: the twin could not return to v%d: %s", session.record.id, before.version, exc)
        return False
    return True
