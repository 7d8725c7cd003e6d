"""The loop's rules between a step's decision and the next step (``EpisodeRunner._step`` applies them): the next
step's directional prior, whether the best candidate is held, whether a transition signal takes effect, what a barren
step leaves, and what a step's record keeps of the decision. Functions of the config and the step's data, with no
state of their own (``record_decision`` writes the step's images to the store, ``after_barren`` the loop's
bookkeeping), so each rule reads on its own; every departure from the paper's text here is a ``[planner]`` option
(services/control/README.md, "Departures from the paper's method")."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from services.control.planner import DirectionalPrior
from services.control.progress import Outcome, Progress
from services.control.records import StepRecord
from services.control.store import EpisodeStore
from shared import tasks
from shared.messages import LAYOUT_VIEW, DecideReply, Segment, ValidateReply
from shared.settings.control import PlannerConfig


def next_prior(
    planner: PlannerConfig,
    step: StepRecord,
    origin: np.ndarray,
    segments: list[Segment],
    scores: dict[int, float],
) -> DirectionalPrior | None:
    """The next step's directional prior from this step's scored segments (S_j by id; a segment without a score
    counts as 0) and, ``[planner] infeasible_penalty``, the targets its filter dropped."""
    blocked = [np.array(c.target) for c in step.candidates if c.status == "dropped"]
    return DirectionalPrior.from_scores(
        origin,
        [s.waypoints[-1] for s in segments],
        [scores.get(s.id, 0.0) for s in segments],
        planner.prior,
        blocked if planner.infeasible_penalty else None,
        planner.prior_temperature,
    )


def retry_prior(
    planner: PlannerConfig,
    step: StepRecord,
    origin: np.ndarray,
    segments: list[Segment],
    scores: dict[int, float],
    rejected: Segment,
    penalise: bool,
) -> DirectionalPrior | None:
    """The guidance after ``rejected`` did not go: the step's scores, with the rejected one's below all others
    when ``penalise``."""
    if penalise:
        scores = {**scores, rejected.id: min(scores.values()) - 1.0}
    return next_prior(planner, step, origin, segments, scores)


def hold_reason(planner: PlannerConfig, variant: str, decision: DecideReply, holds: int) -> str | None:
    """Why the chosen candidate is not executed (``[planner] hold_alignment``), or None when it proceeds.

    The evaluators judged every candidate's task alignment; when even the chosen one moves away from the stage
    goal, executing it would cost a step to undo. Holding keeps the state and samples again, guided by the
    scores. After ``max_holds`` held steps in a row the best candidate proceeds (the evaluators may be wrong).
    """
    if planner.hold_alignment <= 0 or variant == "pivot" or holds >= planner.max_holds:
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


def moved(
    planner: PlannerConfig, validation: ValidateReply, decision: DecideReply, prior: DirectionalPrior | None
) -> Outcome:
    """Where a step leads once the robot reached its validated state."""
    signals = decision.signals
    transition = signals.stage_transition
    gate = planner.transition_gate  # off: the paper's text, the signal always takes effect
    if gate and transition and signals.gripper == "close" and validation.grasped is None:
        transition = False  # the evaluators expected a grasp that did not happen: stay in the stage
    if gate and transition and signals.gripper == "open" and validation.released is None:
        transition = False
    return Outcome(
        "moved", state=validation.state, prior=prior, transition=transition, complete=signals.task_complete
    )


def record_decision(step: StepRecord, decision: DecideReply, store: EpisodeStore) -> None:
    """Keep the decision on the step's record: scores, views, assessments, signals, costs, timings and images."""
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
    step.speculative_calls, step.speculated_sets = decision.speculative_calls, decision.speculated_sets
    step.tokens = sum(e.prompt_tokens + e.completion_tokens for e in decision.evaluators)
    for name, value in decision.timings_ms.items():
        step.timings_ms[f"decide.{name}"] = value
    step.images = {
        ("layout" if image.view == LAYOUT_VIEW else str(image.view)): store.put_image(image.png)
        for image in decision.images
    }


def after_barren(planner: PlannerConfig, progress: Progress) -> None:
    """The loop's bookkeeping after a barren step (nothing feasible, or nothing usable decided), in ``progress``.

    No scores, so no directional prior: Eq. 1 and the prior are defined on the nonempty feasible set, and the next
    step samples unguided. The hold streak ends. ``[planner] barren_reset`` (the project's) restarts the stage's
    schedule, the held steps' trust region on R included: a radius the holds had shrunk would otherwise stay, and
    from a corner every short proposal hits the walls (observed in the maze: R 0.034 m at t' = 0, six barren steps
    in a row, the episode given up). Without it (the paper's reading) t' advances as on any step of the stage.
    """
    progress.barren += 1
    progress.prior, progress.holds = None, 0
    if planner.barren_reset:
        progress.stage_step, progress.trust = 0, math.inf
    else:
        progress.stage_step += 1


def regrasp_stage(
    task: tasks.TaskSpec, stage: int, attached: str | None, resynced: dict[str, Any]
) -> int | None:
    """Where the loop goes after a re-registration that took a body knocked over by the robot (a correction
    ``tipped``, services/twin/resync.py): the earliest stage that grasps such a body, when it is this stage or an
    earlier one and the gripper holds nothing (a body held stays held, and the completion check finds what is left
    undone later); None: the loop goes on where it is."""
    tipped = {c["body"] for c in resynced.get("corrections", []) if c.get("tipped")}
    grasps = [i for body in tipped if (i := task.grasp_stage(body)) is not None and i <= stage]
    return min(grasps) if grasps and attached is None else None
