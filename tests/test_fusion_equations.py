"""Paper Eq. 1-3 and 5 against hand-computed values, the view replacement loop, and the edge cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.fusion import equations as eq
from shared.messages import check_weights

W = np.array([0.25, 0.35, 0.20, 0.20])


def test_view_rank_is_the_mean_weighted_score_over_candidates_and_evaluators():
    # M = 2 evaluators, |F| = 2 candidates
    s = np.array(
        [
            [[8, 6, 4, 10], [2, 2, 2, 2]],
            [[6, 8, 6, 8], [4, 4, 4, 4]],
        ],
        dtype=float,
    )
    # weighted: m0 j0 = 2+2.1+0.8+2 = 6.9; m0 j1 = 2.0; m1 j0 = 1.5+2.8+1.2+1.6 = 7.1; m1 j1 = 4.0
    assert eq.view_rank(s, W) == pytest.approx((6.9 + 2.0 + 7.1 + 4.0) / 4)


def test_disagreement_is_zero_for_one_evaluator_and_the_rms_variance_for_three():
    one = np.array([[[5, 5, 5, 5], [9, 1, 9, 1]]], dtype=float)
    assert eq.disagreement(one, W) == 0.0
    # M = 3, two candidates: weighted scores j0 = (4, 6, 8) -> Var 8/3; j1 = (5, 5, 5) -> 0
    three = np.array([[[4] * 4, [5] * 4], [[6] * 4, [5] * 4], [[8] * 4, [5] * 4]], dtype=float)
    assert eq.disagreement(three, W) == pytest.approx(math.sqrt((8 / 3 + 0) / 2))


def test_fusion_weights_follow_clarity_and_penalize_disagreement():
    alpha = eq.fusion_weights({2: 8.0, 4: 4.0, 8: 8.0}, {2: 0.0, 4: 0.0, 8: 2.0}, lambda_c=0.5)
    # raw: 8, 4, 8 / (1 + 0.5*2) = 4  -> total 16
    assert alpha == pytest.approx({2: 0.5, 4: 0.25, 8: 0.25})
    assert sum(alpha.values()) == pytest.approx(1.0)


def test_all_zero_clarity_weights_the_views_equally():
    assert eq.fusion_weights({1: 0.0, 2: 0.0, 3: 0.0}, {}, 0.5) == pytest.approx(
        {1: 1 / 3, 2: 1 / 3, 3: 1 / 3}
    )


def test_final_score_fuses_evaluator_means_with_the_view_weights():
    per_view = {
        1: np.array([[[10, 10, 10, 10], [2, 2, 2, 2]], [[8, 8, 8, 8], [4, 4, 4, 4]]], dtype=float),
        2: np.array([[[4, 4, 4, 4], [6, 6, 6, 6]], [[6, 6, 6, 6], [6, 6, 6, 6]]], dtype=float),
    }
    scores = eq.final_scores(per_view, {1: 0.75, 2: 0.25}, W)
    # view 1 means: j0 9, j1 3; view 2 means: j0 5, j1 6
    np.testing.assert_allclose(scores, [0.75 * 9 + 0.25 * 5, 0.75 * 3 + 0.25 * 6])


def test_three_evaluators_with_disagreement_end_to_end():
    # Two views; in view B the evaluators disagree on candidate 0, in view A they agree.
    view_a = np.array([[[6] * 4, [4] * 4]] * 3, dtype=float)
    view_b = np.array([[[2] * 4, [4] * 4], [[6] * 4, [4] * 4], [[10] * 4, [4] * 4]], dtype=float)
    sigma = {"a": eq.disagreement(view_a, W), "b": eq.disagreement(view_b, W)}
    assert sigma["a"] == 0.0
    assert sigma["b"] == pytest.approx(math.sqrt(np.var([2, 6, 10]) / 2))
    alpha = eq.fusion_weights({"a": 5.0, "b": 5.0}, sigma, 0.5)
    expected_b = (5 / (1 + 0.5 * sigma["b"])) / (5 + 5 / (1 + 0.5 * sigma["b"]))
    assert alpha["b"] == pytest.approx(expected_b) and alpha["b"] < 0.5
    scores = eq.final_scores({"a": view_a, "b": view_b}, alpha, W)
    np.testing.assert_allclose(scores, [alpha["a"] * 6 + alpha["b"] * 6, 4.0])


def test_an_empty_feasible_set_has_no_view_rank():
    with pytest.raises(ValueError, match="nonempty feasible set"):
        eq.view_rank(np.zeros((1, 0, 4)), W)


@pytest.mark.parametrize(
    ("active", "rank", "unused", "expected", "swaps"),
    [
        pytest.param(
            [1, 2, 3],
            {1: 5, 2: 6, 3: 7, 4: 9, 5: 8, 6: 1},
            [4, 5, 6],
            [4, 5, 3],
            [(1, 4), (2, 5)],
            id="two-swaps",
        ),
        pytest.param([1, 2, 3], {1: 5, 2: 6, 3: 7, 4: 4}, [4], [1, 2, 3], [], id="no-improvement"),
        pytest.param(
            [1, 2, 3], {2: 6, 3: 7, 4: 5}, [4], [4, 2, 3], [(1, 4)], id="unranked-active-goes-first"
        ),
        pytest.param([1, 2, 3], {1: 5, 2: 6, 3: 7}, [4, 5], [1, 2, 3], [], id="unranked-unused-never-enters"),
        pytest.param([1, 2, 3], {1: 5, 2: 5, 3: 5, 4: 5}, [4], [1, 2, 3], [], id="ties-do-not-swap"),
    ],
)
def test_best_unused_view_replaces_the_worst_active_until_no_improvement(
    active, rank, unused, expected, swaps
):
    assert eq.replace_views(active, rank, unused) == (expected, swaps)


def test_weights_must_be_a_distribution():
    with pytest.raises(ValueError, match="summing to 1"):
        check_weights([0.5, 0.5, 0.5, 0.0])
    with pytest.raises(ValueError):
        check_weights([1.2, -0.2, 0.0, 0.0])


@pytest.mark.parametrize("clarity", [(9.0, 9.0, 9.0), (7.0, 8.0, 8.0), (3.0, 9.0, 10.0)])
def test_views_that_answer_alike_fuse_to_their_answer_exactly_whatever_their_weights(clarity):
    """Three views answer 4 for task alignment: the fused criterion is 4.0, not 3.9999999999999996 (alpha = 1/3
    each), which the hold rule (alignment < 4) read as below its threshold when the views' clarities changed."""
    alpha = eq.fusion_weights(dict(zip((1, 4, 7), clarity, strict=True)), dict.fromkeys((1, 4, 7), 0.0), 0.5)
    answer = np.array([[[6.0, 4.0, 7.0, 5.0], [3.0, 9.0, 2.0, 8.0]]])  # one evaluator, two candidates
    fused = eq.fused_criteria(dict.fromkeys((1, 4, 7), answer), alpha)
    assert np.array_equal(fused, answer[0])
    assert fused[0, 1] >= 4.0
