"""The report's mechanism table from step records: where the steps went, how guided they were, and, from the
oracle's true criteria stored with its assessment, how good each pick truly was; and the prior bench, which
measures each directional prior against the known best direction of a still scene."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from services.cli import mechanisms, recovery, report
from services.cli.bench import prior
from services.control.records import EpisodeRecord, StepRecord
from shared.config import PROJECT_ROOT
from shared.errors import ConfigError
from shared.messages import PAPER_WEIGHTS


def _truth(rows: dict[int, tuple[float, float, float, float]]) -> dict:
    keys = ("safety", "alignment", "efficiency", "plausibility")
    return {
        "kind": "assess",
        "truth": [{"id": cid, **dict(zip(keys, row, strict=True))} for cid, row in rows.items()],
    }


def _step(index: int, outcome: str, theta: float, chosen: int | None = None, truth: dict | None = None):
    return StepRecord(
        index=index, stage=0, stage_name="grasp", stage_step=index, count=2, radius=0.1, theta_deg=theta,
        version=index, chosen=chosen, outcome=outcome,
        assessments=[{"kind": "view", "truth": []}] + ([truth] if truth else []),
    )  # fmt: skip


def _episode(status: str, steps: list[StepRecord], variant: str = "full") -> EpisodeRecord:
    return EpisodeRecord(
        id=f"e{len(steps)}", task="sponge_stacking", instruction="i", seed=0, variant=variant,
        evaluators=["oracle"], backend="sim", status=status, created_at=0.0, steps=steps,
    )  # fmt: skip


def test_steps_are_counted_by_outcome_and_picks_measured_against_the_oracles_truth():
    good, poor = (8.0, 9.0, 8.0, 8.0), (8.0, 3.0, 4.0, 8.0)
    steps = [
        # unguided: the truly best picked (regret 0), it advances
        _step(0, "executed T1", 180.0, 1, _truth({1: good, 2: poor})),
        # guided: the worse one picked, it does not advance
        _step(1, "executed T2", 30.0, 2, _truth({1: good, 2: poor})),
        _step(
            2, "held: the best candidate T1 has task alignment 3.0 < 4", 30.0, 1, _truth({1: poor, 2: poor})
        ),
        _step(3, "no feasible candidate", 180.0),
        _step(4, "validation rejected T1: a collision", 45.0, 1, _truth({1: good, 2: good})),
        _step(5, "outage: no evaluator answered", 30.0),  # not evidence: left out
    ]
    (row,) = mechanisms.mechanisms([_episode("succeeded", steps)])
    gap = float(np.dot(np.subtract(good, poor), PAPER_WEIGHTS))
    assert (row["steps"], row["executed_steps"], row["held_steps"], row["barren_steps"]) == (5, 2, 1, 1)
    assert row["rejected_steps"] == 1 and row["successes"] == 1
    assert row["guided_share"] == pytest.approx(3 / 5) and row["cone_deg_median"] == 30.0
    assert row["decided_with_truth"] == 4
    assert row["pick_best_share"] == pytest.approx(3 / 4)  # the tie in step 4 counts as the best
    assert row["regret_mean"] == pytest.approx(gap / 4, abs=1e-3)
    assert row["advancing_share"] == pytest.approx(2 / 4)  # alignment 9 twice, 3 twice
    best = float(np.dot(good, PAPER_WEIGHTS))
    assert row["best_true_unguided_median"] == pytest.approx(best, abs=1e-3)
    assert row["best_true_guided_median"] == pytest.approx(best, abs=1e-3)  # steps 1 and 4: good; 2: poor
    assert row["chosen_alignment_mean"] == pytest.approx((9 + 3 + 3 + 9) / 4)
    assert row["best_alignment_guided_mean"] == pytest.approx((9 + 3 + 9) / 3)
    assert row["best_alignment_unguided_mean"] == pytest.approx(9.0)
    assert row["set_alignment_unguided_mean"] == pytest.approx(6.0)
    assert row["set_alignment_guided_mean"] == pytest.approx((6 + 3 + 9) / 3)


def test_a_vlm_reply_has_no_truth_and_the_report_shows_the_table_without_it():
    steps = [_step(0, "executed T1", 180.0, 1), _step(1, "executed T1", 30.0, 1)]
    steps[0].speculation, steps[1].speculation = "miss", "hit"
    records = [_episode("failed", steps), _episode("succeeded", steps[:1], variant="vgtg")]
    rows = mechanisms.mechanisms(records)
    assert [r["variant"] for r in rows] == ["full", "vgtg"]
    assert all(r["pick_best_share"] is None and r["decided_with_truth"] == 0 for r in rows)
    assert rows[0]["speculation_hit_share"] == 0.5
    text = report.markdown(records)
    assert "## Mechanisms" in text and "| full | sponge_stacking | 2 | 2 |" in text


@pytest.mark.slow
def test_the_prior_bench_measures_each_rule_against_the_known_best_direction_and_repeats_itself():
    """``ag bench prior`` measures each rule against the known best direction, and a second run repeats it.
    Slow: the bench's guidance loop twice, 400-direction truth per step with the study's perception model."""
    args = argparse.Namespace(
        config=str(PROJECT_ROOT / "configs" / "study.toml"), set=[], task="sponge_stacking", seed=0, steps=2,
        repeats=1, rules="best_gradient,softmax", argv=[],
    )  # fmt: skip
    first, again = prior.measure(args), prior.measure(args)
    assert first["rules"] == again["rules"]  # seeded: the sampler, the oracle's fields
    assert np.linalg.norm(first["best_direction"]) == pytest.approx(1.0, abs=0.01)
    assert first["oracle"] == {"noise": 0.5, "correlation_m": 0.02, "fresh": 0.0}
    for rule in ("best_gradient", "softmax"):
        row = first["rules"][rule]
        assert len(row["per_step"]) == 2 and 0.0 <= row["angle_deg_median_late"] <= 180.0
        assert 1.0 <= row["chosen_alignment_mean"] <= row["best_alignment_mean"] <= 10.0
    with pytest.raises(ConfigError, match="--rules"):
        prior.measure(argparse.Namespace(**{**vars(args), "rules": "median"}))


def test_the_recovery_table_counts_false_completions_halts_checks_tipped_bodies_and_regressions():
    checked = _step(0, "executed T1; the completion check refused it, back to stage grasp", 180.0)
    checked.confirmation = {"verdict": "refused", "calls": 2}
    confirmed = _step(1, "executed T2", 30.0)
    confirmed.confirmation = {"verdict": "confirmed", "calls": 2}
    tipped = _step(2, "executed T3", 30.0)
    tipped.resync = {"corrections": [{"body": "yellow_sponge", "tipped": True}], "regrasp": {"stage": 0}}
    regressed = _step(3, "stage regressed: the evaluators see stage grasp's result undone", 30.0)
    ok = _episode("succeeded", [checked, tipped, regressed, confirmed])
    false = _episode("failed", [_step(0, "executed T1", 180.0)])
    false.reason = "the evaluators signalled completion but the task is not achieved: offset 12 mm"
    halted = _episode("failed", [_step(0, "executed T1", 180.0), _step(1, "executed T2", 30.0)])
    halted.reason = "re-registration refused: blue_sponge seen by sim 200 mm / 3 deg from the twin"
    (row,) = recovery.recovery([ok, false, halted])
    assert (row["episodes"], row["successes"], row["false_completions"], row["bound_halts"]) == (3, 1, 1, 1)
    assert (row["checks_confirmed"], row["checks_refused"], row["checks_unanswered"]) == (1, 1, 0)
    assert row["check_calls"] == 4 and row["check_calls_per_episode"] == round(4 / 3, 3)
    assert (row["tipped"], row["regrasps"], row["regressions"]) == (1, 1, 1)
    assert recovery.totals([row, row])["false_completions"] == 2
    table = report.markdown([ok, false, halted])
    assert (
        "## Recovery" in table
        and "| full | sponge_stacking | 1/3 | 1 | 1 | 1 / 1 / 0 | 1.333 | 1 (1) | 1 |" in table
    )
    # Nothing of it happened: no section.
    assert (
        recovery.markdown(recovery.recovery([_episode("succeeded", [_step(0, "executed T1", 180.0)])]), False)
        == []
    )
