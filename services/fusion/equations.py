"""The paper's fusion equations, as pure functions over score arrays.

Notation (paper §III-B, Appendix A): ``s[m, j, k]`` is evaluator m's score of candidate j on criterion k in one view,
``w`` the criterion weights (non-negative, summing to 1), ``q_v`` a view's clarity/usefulness answer. The equation
numbers are the paper's:

- Eq. 1  view ranking      s_v = 1/(|F| M) Σ_j Σ_m Σ_k w_k s[m, j, k]
- Eq. 2  fusion weights    α_v = (q_v / (1 + λ_C σ_v)) / Σ_u (q_u / (1 + λ_C σ_u))
- Eq. 3  final score       S_j = Σ_v α_v Σ_k w_k (1/M Σ_m s[m, j, k])
- Eq. 7  disagreement      σ_v = sqrt( 1/|F| Σ_j Var_m( Σ_k w_k s[m, j, k] ) ),  σ_v = 0 for M = 1

Edge cases, defined rather than accidental: an empty feasible set has no view score (``ValueError``: there is
nothing to rank); when every retained view answers q = 0 (the denominator of Eq. 2 is not positive) the views are
weighted equally; a view with no valid answer does not enter fusion at all (its α is 0 and the others renormalize).
"""

from __future__ import annotations

import numpy as np


def weighted(scores: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Σ_k w_k s[..., k]: the criterion-weighted score of every (evaluator, candidate)."""
    return np.asarray(scores, dtype=np.float64) @ weights


def view_rank(scores: np.ndarray, weights: np.ndarray) -> float:
    """Eq. 1 for one view: ``scores`` is (M, |F|, 4)."""
    scores = np.asarray(scores, dtype=np.float64)
    if scores.ndim != 3 or scores.shape[1] == 0 or scores.shape[0] == 0:
        raise ValueError("view ranking needs a nonempty feasible set and at least one evaluator")
    return float(weighted(scores, weights).mean())


def disagreement(scores: np.ndarray, weights: np.ndarray) -> float:
    """Eq. 7 (σ_v) for one view: population variance across evaluators, averaged over candidates, square-rooted."""
    scores = np.asarray(scores, dtype=np.float64)
    if scores.shape[0] <= 1:
        return 0.0
    per_candidate = weighted(scores, weights)  # (M, |F|)
    return float(np.sqrt(np.mean(np.var(per_candidate, axis=0))))


def fusion_weights(clarity: dict[int, float], sigma: dict[int, float], lambda_c: float) -> dict[int, float]:
    """Eq. 2 (α_v) over the retained views; equal weights when no view has positive clarity."""
    if not clarity:
        return {}
    raw = {v: max(0.0, clarity[v]) / (1.0 + lambda_c * sigma.get(v, 0.0)) for v in clarity}
    total = sum(raw.values())
    if total <= 0:
        return {v: 1.0 / len(raw) for v in raw}
    return {v: value / total for v, value in raw.items()}


FUSED_DECIMALS = 9  # fused criteria are rounded here: far below any score step, far above the float error


def fused_criteria(per_view: dict[int, np.ndarray], alpha: dict[int, float]) -> np.ndarray:
    """Eq. 3 before the criterion weights: (|F|, 4) of sum_v alpha_v mean_m s_{m,v,j,k}."""
    total: np.ndarray | None = None
    for view, scores in per_view.items():
        contribution = alpha[view] * np.asarray(scores, dtype=np.float64).mean(axis=0)
        total = contribution if total is None else total + contribution
    if total is None:
        raise ValueError("no view to fuse")
    # The answers are integers (or a VLM's decimals) and the weights sum to 1, so equal answers fuse to the answer;
    # in floating point they do not (three views at alpha = 1/3 answering 4 give 3.9999999999999996), and a
    # threshold on a fused criterion ([planner] hold_alignment = 4) read that as below it. Rounded to 1e-9, the error
    # of the weights is gone and no decision hangs on it.
    return np.round(total, FUSED_DECIMALS)


def final_scores(per_view: dict[int, np.ndarray], alpha: dict[int, float], weights: np.ndarray) -> np.ndarray:
    """Eq. 3: ``per_view[v]`` is (M_v, |F|, 4) for each retained view; returns S_j for every candidate."""
    return weighted(fused_criteria(per_view, alpha), weights)


def replace_views(
    active: list[int], rank: dict[int, float], unused: list[int]
) -> tuple[list[int], list[tuple[int, int]]]:
    """The best unused view replaces the worst active view while it ranks higher; repeat until no improvement.

    Views without a rank (no valid answer) are treated as worst among the active and are never brought in.
    """
    active = list(active)
    pool = [v for v in unused if v in rank]
    swaps: list[tuple[int, int]] = []
    while pool:
        worst = min(active, key=lambda v: (rank.get(v, -np.inf), -v))
        best = max(pool, key=lambda v: (rank[v], -v))
        if rank[best] <= rank.get(worst, -np.inf):
            break
        active[active.index(worst)] = best
        pool.remove(best)  # the replaced view ranks below every active view now: it can never come back
        swaps.append((worst, best))
    return active, swaps
