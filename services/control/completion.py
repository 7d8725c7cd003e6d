"""The completion check (``[control] confirm_completion``): a completion signal is confirmed by looking again.

The evaluators signal ``task_complete`` while judging candidates, before the robot moved: from the twin's prediction
of a segment's end. What the robot then did can differ (a ring released 1 cm off, a stack knocked apart in the last
release). So once the step that signalled completion has executed, the world is re-registered from perception
(``[twin] resync``, when on; exactly: every consistent observation moves its body, however small the difference, so
the check judges what is seen rather than a belief the usual 5 mm threshold left standing) and fusion asks every evaluator one more question on fresh views of that state, drawn
without candidates: is the task complete, and if not, which stage is unfinished (``keys.FUSION_CONFIRM``).

- confirmed (more than half of those that answered): the episode ends as the signal said, judged as every episode
  is (the simulated world where it can see the task, else the twin and a person's verdict);
- refused: the episode goes on in the stage the evaluators name as unfinished (the most named; ties: the earliest;
  none named: the current stage), with N, R, theta and the prior reset as on any stage transition. A repeated
  refusal of the same stage is counted in the record (``repeat``); the steps it takes come from the same budget;
- no usable answer (fusion or every evaluator silent): the episode ends as the signal said, and the record says
  the check went unanswered.

The step that signalled completion records the check in ``StepRecord.confirmation`` (both answers: the signal in
its decision, the check here), and its calls, tokens and cost count in that step's and the episode's cost. With
``confirm_completion = false`` (``configs/paper.toml``) the episode ends on the signal, as in the paper.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal

from services.control.records import StepRecord
from services.control.session import EpisodeSession
from shared import keys
from shared.errors import NoResponder, RequestTimeout
from shared.messages import ConfirmReply, ConfirmRequest, TwinState


@dataclass(frozen=True)
class Checked:
    """What the check found: ``verdict`` and, refused, the stage to go on in; the state re-registered (or not)."""

    verdict: Literal["confirmed", "refused", "unanswered", "halted"]
    state: TwinState
    stage: int | None = None
    reason: str = ""


async def check_completion(
    session: EpisodeSession,
    step: StepRecord,
    state: TwinState,
    stage: int,
    active_views: list[int],
    refusals: dict[int, int],
) -> Checked:
    """Re-register, then ask fusion whether the task is complete; the step records both (module docstring)."""
    config, record = session.config, session.record
    started = time.perf_counter()
    check: dict[str, Any] = {}
    if config.resync_enabled:
        # Exact: the task is judged on what is seen. With the usual threshold a body 5 mm from the twin's belief is
        # left where the twin believes it, and a 10 mm tolerance is then judged on a belief up to 5 mm off (seen in
        # the study: a roll 8.4 mm off in the world judged 10.9 mm off, a success refused).
        synced = await session.resync(state, time.time(), exact=True)
        check["resync"] = synced.record
        if synced.halt:
            check["verdict"] = "halted"
            _record(session, step, check, started)
            return Checked("halted", state, reason=synced.halt)
        state = synced.state
    context = session.task.context(stage, session.scene, with_stages=True)
    request = ConfirmRequest(
        episode_id=record.id,
        step=step.index if step.serial_index is None else step.serial_index,
        version=state.version,
        task=context.model_copy(update={"instruction": record.instruction}),
        evaluators=record.evaluators,
        active_views=step.active_views or active_views,
        seed=record.seed,
    )
    reply: ConfirmReply | None = None
    try:
        reply = await session.bus.request_while_alive(
            keys.FUSION_CONFIRM.key(config.cell, config.fusion.instance),
            keys.FUSION_CONFIRM,
            request,
            timeout=config.fusion.timeout_s,
            service="fusion",
            instance=config.fusion.instance,
        )
    except (NoResponder, RequestTimeout) as exc:
        check.update(verdict="unanswered", reason=f"fusion did not answer: {exc}")
        _record(session, step, check, started)
        return Checked("unanswered", state, reason=check["reason"])
    _count_cost(session, step, reply, check)
    for image in reply.images:
        step.images["confirm"] = session.store.put_image(image.png)
    check.update(
        version=state.version,
        views=reply.views,
        answers={name: a.model_dump() for name, a in reply.answers.items()},
        reason=reply.reason,
    )
    if reply.confirmed is None:
        check["verdict"] = "unanswered"
        _record(session, step, check, started)
        return Checked("unanswered", state, reason=reply.reason)
    if reply.confirmed:
        check["verdict"] = "confirmed"
        _record(session, step, check, started)
        return Checked("confirmed", state, reason=reply.reason)
    back = (
        stage if reply.unfinished_stage is None else min(reply.unfinished_stage, len(session.task.stages) - 1)
    )
    refusals[back] = refusals.get(back, 0) + 1
    check.update(
        verdict="refused", stage=back, stage_name=session.task.stages[back].name, repeat=refusals[back]
    )
    _record(session, step, check, started)
    return Checked("refused", state, stage=back, reason=reply.reason)


def _count_cost(
    session: EpisodeSession, step: StepRecord, reply: ConfirmReply, check: dict[str, Any]
) -> None:
    """The check's calls, tokens and cost: the step's (it asked them) and the episode's (already summed the step)."""
    calls = sum(o.calls for o in reply.evaluators)
    tokens = sum(o.prompt_tokens + o.completion_tokens for o in reply.evaluators)
    cost = sum(o.cost_usd for o in reply.evaluators)
    step.vlm_calls += calls
    step.tokens += tokens
    session.record.vlm_calls += calls
    session.record.tokens += tokens
    session.record.cost_usd += cost
    check.update(
        calls=calls, tokens=tokens, cost_usd=cost, evaluators=[o.model_dump() for o in reply.evaluators]
    )


def _record(session: EpisodeSession, step: StepRecord, check: dict[str, Any], started: float) -> None:
    step.confirmation = check
    step.timings_ms["confirm_ms"] = (time.perf_counter() - started) * 1000
    session.save(step)  # the step was final before the check: its record is written again with it
    session.event("completion_checked", step.index, verdict=check.get("verdict"), stage=check.get("stage"))
