"""The fusion of one step's assessment answers into a choice: pure, so the decider and ``ag replay`` share it.

Given every evaluator's answer to the assessment question (the active views, side by side), ``fuse`` checks each
answer's validity, leaves out evaluators without a valid view, and fuses the rest with the paper's equations
(``services.fusion.equations``: Eq. 7 σ_v, Eq. 2 α_v, Eq. 3 S_j), or, for the PIVOT-style baseline, counts the
evaluators' ranked picks (Borda). The global signals are the evaluators' majority. With fewer than ``quorum`` valid
evaluators nothing is chosen: the robot does not move.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from services.fusion import equations as eq
from shared.messages import (
    AXIS_ANGLE_DEG,
    AssessReply,
    OrientationRelation,
    PromptKind,
    Signals,
    ViewAssessment,
)

NO_VALID_VIEW = "no valid view in its assessment"


def valid_answer(answer: ViewAssessment, ids: set[int], prompt: PromptKind) -> bool:
    """An answer fusion can use: marked valid, and scoring exactly the step's candidates (or picking among them)."""
    if not answer.valid:
        return False
    if prompt == "pivot":
        return bool(answer.picks) and set(answer.picks) <= ids
    return {s.id for s in answer.scores} == ids and len(answer.scores) == len(ids)


def score_matrix(reply: AssessReply, view: int, ids: list[int], prompt: PromptKind) -> np.ndarray | None:
    """(|F|, 4) scores of one evaluator in one view, rows in ``ids`` order, or None when that answer is not valid."""
    for answer in reply.views:
        if answer.view != view:
            continue
        if prompt == "pivot" or not valid_answer(answer, set(ids), prompt):
            return None
        by_id = {s.id: s.as_vector() for s in answer.scores}
        return np.stack([by_id[i] for i in ids])
    return None


def fuse_relation(
    answers: list[tuple[ViewAssessment, float]],
) -> OrientationRelation | None:
    """The orientation relation of the step from the views' answers, each with its weight (α_v / M).

    The relation's meaning is what is voted on, not its wording: an align relation means a yaw offset of the object
    relative to the reference (``+x`` along ``+y`` and ``-y`` along ``+x`` are the same), so the offset with the
    most weight wins; tilts are averaged by their weighted median. A kind the views disagree on is decided by
    weight too. None when no answer gave a relation.
    """
    align: dict[float, float] = {}
    tilts: list[tuple[float, float]] = []
    for answer, weight in answers:
        relation = answer.relation
        if relation is None or weight <= 0:
            continue
        if relation.kind == "align":
            offset = relation.yaw_offset_deg
            align[offset] = align.get(offset, 0.0) + weight
        else:
            tilts.append((float(relation.tilt_deg or 0.0), weight))
    tilt_weight = sum(w for _, w in tilts)
    if not align and not tilts:
        return None
    if sum(align.values()) >= tilt_weight and align:
        offset = max(sorted(align), key=lambda o: align[o])  # ties: the smallest offset, deterministically
        return OrientationRelation(kind="align", object_axis="+x", target_axis=axis_named(offset))  # type: ignore[arg-type]
    tilts.sort()
    half, running = tilt_weight / 2, 0.0
    for angle, weight in tilts:
        running += weight
        if running >= half:
            return OrientationRelation(kind="tilt", tilt_deg=angle)
    return OrientationRelation(kind="tilt", tilt_deg=tilts[-1][0])


def axis_named(angle_deg: float) -> str:
    """The axis at ``angle_deg`` (a multiple of 90) about a body's z axis."""
    return next(axis for axis, angle in AXIS_ANGLE_DEG.items() if angle == round(angle_deg) % 360)


def vote(signals: list[Signals | None]) -> Signals:
    """Majority of the evaluators' global signals; a tie keeps the gripper still and the stage as it is."""
    present = [s for s in signals if s is not None]
    if not present:
        return Signals()
    gripper = Counter(s.gripper for s in present).most_common()
    top = gripper[0][0] if len(gripper) == 1 or gripper[0][1] > gripper[1][1] else "none"
    half = len(present) / 2
    named = Counter(s.regress_to for s in present if s.regress_to is not None).most_common(1)
    return Signals(
        gripper=top,
        stage_transition=sum(s.stage_transition for s in present) > half,
        task_complete=sum(s.task_complete for s in present) > half,
        # More than half name the same earlier stage undone: the loop goes back there ([control] stage_regression).
        regress_to=named[0][0] if named and named[0][1] > half else None,
    )


@dataclass
class Fusion:
    """What fusion decided: the choice (None: nothing moves), S_j per candidate, the signals, and the per-view terms."""

    chosen: int | None
    scores: dict[int, float]
    signals: Signals
    reason: str = ""  # why nothing was chosen
    relation: OrientationRelation | None = None  # the stage's orientation relation, fused (``fuse_relation``)
    invalid: dict[str, str] = field(default_factory=dict)  # evaluators fusion left out, and why
    clarity: dict[int, float] = field(default_factory=dict)  # q_v, averaged over the valid evaluators
    sigma: dict[int, float] = field(default_factory=dict)  # σ_v (Eq. 7)
    alpha: dict[int, float] = field(default_factory=dict)  # α_v (Eq. 2)
    # Eq. 3 before the criterion weights, per candidate: Σ_v α_v mean_m s_{m,v,j,k} (safety, alignment, ...)
    criteria: dict[int, tuple[float, float, float, float]] = field(default_factory=dict)


def fuse(
    ids: list[int],
    active: list[int],
    answers: dict[str, AssessReply],
    *,
    asked: list[str],
    weights: np.ndarray,
    lambda_c: float,
    prompt: PromptKind,
    quorum: int,
    failed: dict[str, str] | None = None,
) -> Fusion:
    """Fuse the assessment ``answers`` (evaluator name -> reply) of the evaluators ``asked``.

    ``failed`` names evaluators that already failed a call of this step (a ranking question that timed out): they
    do not enter fusion, whatever they answered here.
    """
    failed = dict(failed or {})
    id_set = set(ids)
    invalid = {
        name: NO_VALID_VIEW
        for name, reply in answers.items()
        if name not in failed
        and not any(valid_answer(a, id_set, prompt) for a in reply.views if a.view in active)
    }
    valid = [name for name in answers if name not in failed and name not in invalid]
    if len(valid) < quorum:
        left_out = {name: "no answer" for name in asked if name not in answers} | failed | invalid
        reasons = "; ".join(f"{name}: {why}" for name, why in left_out.items())
        return Fusion(
            chosen=None,
            scores={},
            signals=Signals(),
            reason=f"{len(valid)} of {len(asked)} evaluators gave valid answers, quorum is {quorum} ({reasons})",
            invalid=invalid,
        )
    signals = vote([answers[name].signals for name in valid])

    def judged(alpha: dict[int, float]) -> OrientationRelation | None:
        # Each valid view answer's relation counts with its view's fusion weight, shared by the evaluators.
        weighted = [
            (answer, alpha.get(answer.view, 1.0) / len(valid))
            for name in valid
            for answer in answers[name].views
            if answer.view in active and valid_answer(answer, id_set, prompt)
        ]
        return fuse_relation(weighted)

    if prompt == "pivot":
        points: Counter[int] = Counter()
        for name in valid:
            for answer in answers[name].views:
                for rank, cid in enumerate(answer.picks):
                    points[cid] += len(answer.picks) - rank
        chosen = max(ids, key=lambda c: (points[c], -c))
        return Fusion(
            chosen, {i: float(points[i]) for i in ids}, signals, invalid=invalid, relation=judged({})
        )

    per_view: dict[int, np.ndarray] = {}
    clarity: dict[int, float] = {}
    sigma: dict[int, float] = {}
    for view in active:
        stack, qs = [], []
        for name in valid:
            matrix = score_matrix(answers[name], view, ids, prompt)
            if matrix is None:
                continue
            stack.append(matrix)
            qs.append(next(a.clarity for a in answers[name].views if a.view == view))
        if stack:
            per_view[view] = np.stack(stack)
            clarity[view] = float(np.mean(qs))
            sigma[view] = eq.disagreement(per_view[view], weights)
    alpha = eq.fusion_weights(clarity, sigma, lambda_c)
    criteria = eq.fused_criteria(per_view, alpha)
    scores = eq.weighted(criteria, weights)
    return Fusion(
        chosen=ids[int(np.argmax(scores))],
        scores={i: float(s) for i, s in zip(ids, scores, strict=True)},
        signals=signals,
        invalid=invalid,
        relation=judged(alpha),
        clarity=clarity,
        sigma=sigma,
        alpha=alpha,
        criteria={i: tuple(float(c) for c in row) for i, row in zip(ids, criteria, strict=True)},  # type: ignore[misc]
    )
