"""The episode loop's state between steps (``Progress``), what a step leads to (``Outcome``), and a step the robot
is still executing while the next one is planned (``InFlight``, ``[control] plan_ahead``)."""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field
from typing import Any

from services.control.planner import DirectionalPrior, Schedule
from services.control.records import StepRecord
from services.control.resync import ResyncOutcome
from shared.messages import TwinState


@dataclass
class Outcome:
    # barren | outage | held | rejected | moved | missed (a grasp closed on nothing) | halted | discarded | regressed
    kind: str
    state: TwinState | None = None
    prior: DirectionalPrior | None = None
    transition: bool = False
    complete: bool = False
    regress_to: int | None = (
        None  # regressed: the earlier stage the evaluators see undone ([control] stage_regression)
    )
    # [control] plan_ahead: the validated step's execution, still running; the fields above are what it leads to
    # when the robot reaches the validated state (``kind == "moved"``), the task's result is what it did.
    pending: asyncio.Task[Outcome] | None = None


@dataclass
class Progress:
    """The loop's bookkeeping between steps: where planning stands, the budgets, the guidance."""

    state: TwinState  # the committed state the next step plans from
    stage: int = 0
    stage_step: int = 0  # t'
    planned: int = 0  # steps that count toward max_steps (outages and discarded steps do not)
    barren: int = 0
    trust: float = math.inf  # the held-step trust region on R (``[planner] hold_shrink``)
    holds: int = 0  # consecutive held steps (``[planner] hold_alignment``)
    prior: DirectionalPrior | None = None
    active_views: list[int] = field(default_factory=list)
    view_prior: list[tuple[int, float]] = field(default_factory=list)
    outage_since: float | None = None
    outage_steps: int = 0
    # [twin] resync: when the world last came to rest (re-register from what was seen since before the next step),
    # and the record of a re-registration for the next step to carry
    rest_since: float | None = None
    resynced: dict[str, Any] = field(default_factory=dict)
    # [control] confirm_completion: refused completion checks so far, per stage gone on in
    refusals: dict[int, int] = field(default_factory=dict)
    # [control] stage_regression: regressions so far, per stage gone back to
    regressions: dict[int, int] = field(default_factory=dict)


@dataclass
class InFlight:
    """Plan-ahead: a validated step the robot is executing while the next step is planned from its state."""

    step: StepRecord
    task: asyncio.Task[Outcome]
    before: Progress  # the bookkeeping before this step's expected outcome was applied
    plan: Schedule
    settled: bool | None = None  # once known: whether the step planned on this one's state may go on
    resynced: ResyncOutcome | None = None  # the re-registration after it executed ([twin] resync)

    async def executed(self) -> bool:
        """Wait for the robot; whether it reached the state the step was validated to."""
        try:
            outcome = await asyncio.shield(self.task)
        except asyncio.CancelledError:
            if self.task.cancelled():
                return False
            raise
        except Exception:
            return False
        return outcome.kind == "moved"
