"""What a study's step records say about why a cell did what it did: where the steps went, how guided they were,
and, with the oracle, how good each pick truly was.

A table of the report (``report.md``, "Mechanisms") and ``results.json``'s ``mechanisms``, per cell (setup,
evaluators, variant, task), from the steps of every episode:

- where the steps went: executed, held (``[planner] hold_alignment``), barren (nothing feasible, or nothing usable
  decided), rejected by the validation gate or refused by the executor;
- guidance: the share of steps that sampled inside a cone (θ < 180°, a directional prior) and the median cone;
- speculation (``[fusion] speculate``): the share of steps whose kept views were the speculated ones (one VLM round);
- with the oracle evaluator, whose assessment reply carries its privileged true criteria (``AssessReply.truth``;
  no decision reads them): per decided step, the true S_j of every candidate under the paper's weights, and so
  ``best_true`` (the best candidate the step was shown), ``regret`` (best minus the chosen one's), ``pick_best``
  (the share of steps whose pick was the truly best one, ties included) and the chosen candidate's true task
  alignment (``advancing``: the share above the oracle's no-progress 4; its mean: the oracle's alignment is
  4 + 6 x the share of the cost to go a motion removes, so it measures progress per step), and the best true
  alignment a step's candidates offered and their mean (how well the cone points: a uniform set's mean is near
  the no-progress 4), guided and unguided. ``best_*`` and ``set_*`` of guided against unguided steps say whether
  the cone brought better candidates; ``regret`` says how much the perceived scores cost.

These are oracle measurements of a simulation study, for reading the mechanism behind a table; a VLM's reply has
no truth and leaves those columns empty.
"""

from __future__ import annotations

import statistics
from collections import defaultdict
from typing import Any

import numpy as np

from services.control.records import EpisodeRecord, StepRecord
from shared.messages import PAPER_WEIGHTS

WEIGHTS = np.array(PAPER_WEIGHTS)
NO_PROGRESS = 4.0  # the oracle's task alignment of a motion that neither nears nor leaves the stage goal
KINDS = ("executed", "held", "barren", "rejected", "refused", "other")


def step_kind(step: StepRecord) -> str:
    """What the step came to, from its recorded outcome."""
    outcome = step.outcome
    if outcome.startswith("executed"):
        return "executed"
    if outcome.startswith("held"):
        return "held"
    if outcome.startswith(("no feasible candidate", "no decision")):
        return "barren"
    if outcome.startswith("validation rejected"):
        return "rejected"
    if outcome.startswith("executor refused"):
        return "refused"
    return "other"


def true_scores(step: StepRecord) -> dict[int, np.ndarray] | None:
    """The oracle's true criteria per candidate of the step's assessment (the first reply that carries them)."""
    for reply in step.assessments:
        truth = reply.get("truth") or []
        if reply.get("kind") == "assess" and truth:
            return {
                int(t["id"]): np.array([t["safety"], t["alignment"], t["efficiency"], t["plausibility"]])
                for t in truth
            }
    return None


def _median(values: list[float]) -> float | None:
    return round(float(statistics.median(values)), 3) if values else None


def _mean(values: list[float]) -> float | None:
    return round(float(np.mean(values)), 3) if values else None


def _share(flags: list[bool]) -> float | None:
    return round(sum(flags) / len(flags), 3) if flags else None


Cell = tuple[str, str, str, str]


def cells(records: list[EpisodeRecord]) -> list[tuple[Cell, list[EpisodeRecord]]]:
    """The report's cells (setup, evaluators, variant, task) in order, each with its episodes."""
    grouped: dict[Cell, list[EpisodeRecord]] = defaultdict(list)
    for record in records:
        grouped[(record.setup or "-", "+".join(record.evaluators), record.variant, record.task)].append(
            record
        )
    return sorted(grouped.items())


def cell_columns(cell: Cell, episodes: list[EpisodeRecord]) -> dict[str, Any]:
    """The columns every per-cell table starts with: the cell, its episodes and its successes."""
    setup, evaluators, variant, task = cell
    return {
        "setup": setup,
        "evaluators": evaluators,
        "variant": variant,
        "task": task,
        "episodes": len(episodes),
        "successes": sum(r.status == "succeeded" for r in episodes),
    }


def mechanisms(records: list[EpisodeRecord]) -> list[dict[str, Any]]:
    """One row per cell: where its steps went and how good its picks were (see the module's docstring)."""
    rows = []
    for cell, episodes in cells(records):
        steps = [s for r in episodes for s in r.steps if s.decided]
        kinds = {k: 0 for k in KINDS}
        guided, cones, hits = [], [], []
        regret, pick_best, advancing, chosen_alignment = [], [], [], []
        best_alignment: dict[bool, list[float]] = {True: [], False: []}
        set_alignment: dict[bool, list[float]] = {True: [], False: []}  # the mean over a step's candidates
        best: dict[bool, list[float]] = {
            True: [],
            False: [],
        }  # guided -> best true S_j of a step's candidates
        for step in steps:
            kinds[step_kind(step)] += 1
            if step.speculation in ("hit", "miss"):
                hits.append(step.speculation == "hit")
            is_guided = step.theta_deg < 180.0
            guided.append(is_guided)
            if is_guided:
                cones.append(step.theta_deg)
            truth = true_scores(step)
            if truth is None or step.chosen not in truth:
                continue
            totals = {cid: float(vector @ WEIGHTS) for cid, vector in truth.items()}
            top = max(totals.values())
            best[is_guided].append(top)
            regret.append(top - totals[step.chosen])
            pick_best.append(totals[step.chosen] >= top - 1e-9)
            advancing.append(float(truth[step.chosen][1]) > NO_PROGRESS)
            chosen_alignment.append(float(truth[step.chosen][1]))
            best_alignment[is_guided].append(max(float(v[1]) for v in truth.values()))
            set_alignment[is_guided].append(float(np.mean([v[1] for v in truth.values()])))
        rows.append(
            {
                **cell_columns(cell, episodes),
                "steps": len(steps),
                **{f"{k}_steps": v for k, v in kinds.items()},
                "guided_share": _share(guided),
                "cone_deg_median": _median(cones),
                "speculation_hit_share": _share(hits),
                "decided_with_truth": len(regret),
                "regret_median": _median(regret),
                "regret_mean": _mean(regret),
                "pick_best_share": _share(pick_best),
                "advancing_share": _share(advancing),
                "best_true_guided_median": _median(best[True]),
                "best_true_unguided_median": _median(best[False]),
                "chosen_alignment_mean": _mean(chosen_alignment),
                "best_alignment_guided_mean": _mean(best_alignment[True]),
                "best_alignment_unguided_mean": _mean(best_alignment[False]),
                "set_alignment_guided_mean": _mean(set_alignment[True]),
                "set_alignment_unguided_mean": _mean(set_alignment[False]),
            }
        )
    return rows


def markdown(rows: list[dict[str, Any]], several_setups: bool) -> list[str]:
    """The report's "Mechanisms" section (empty without steps)."""
    rows = [r for r in rows if r["steps"]]
    if not rows:
        return []

    def show(value: Any) -> str:
        return "–" if value is None else str(value)

    lines = [
        "## Mechanisms — where the steps went and how good the picks were",
        "",
        "Steps by outcome; guided: share of steps sampled in a cone (θ < 180°) and its median; speculation hits: "
        "share of speculated steps whose kept views were the speculated ones; with the oracle, "
        "from its true criteria (paper weights): pick best (share of decided steps whose pick was the truly best "
        "candidate), regret (mean true S of the best minus the chosen), advancing (share of picks whose true task "
        "alignment is above 4), the chosen candidate's mean true alignment (progress: 4 is none, 10 the goal) and "
        "the best and the mean true alignment among a step's candidates, guided and unguided steps "
        "(services/cli/mechanisms.py).",
        "",
        "| Variant | Task | steps | executed | held | barren | rejected | guided (cone) | speculation hits "
        "| pick best | regret | advancing | chosen alignment | best alignment guided / unguided "
        "| set's mean alignment guided / unguided |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        variant = f"{r['variant']} ({r['setup']})" if several_setups else r["variant"]
        cone = f"{show(r['guided_share'])} ({show(r['cone_deg_median'])}°)"
        lines.append(
            f"| {variant} | {r['task']} | {r['steps']} | {r['executed_steps']} | {r['held_steps']} | "
            f"{r['barren_steps']} | {r['rejected_steps'] + r['refused_steps']} | {cone} | "
            f"{show(r['speculation_hit_share'])} | {show(r['pick_best_share'])} | {show(r['regret_mean'])} | {show(r['advancing_share'])} | "
            f"{show(r['chosen_alignment_mean'])} | "
            f"{show(r['best_alignment_guided_mean'])} / {show(r['best_alignment_unguided_mean'])} | "
            f"{show(r['set_alignment_guided_mean'])} / {show(r['set_alignment_unguided_mean'])} |"
        )
    lines.append("")
    return lines
