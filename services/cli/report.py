"""The evaluation report: the paper's table shapes, computed from the episodes in a store.

Every number comes from the store's records, so the tables always match the episodes behind them. This is a
simulation study: the simulated world stands in for the real cell and the evaluators are whatever ran (the oracle
evaluator is an oracle, not a VLM); the numbers are not the paper's real-robot results.
"""

from __future__ import annotations

import json
import math
import statistics
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.cli import breakdown, mechanisms, recovery
from services.control.records import EpisodeRecord, StepRecord
from shared.errors import ConfigError
from shared.messages import CRITERIA, VARIANTS, policy_name

CATEGORIES = (
    "evaluator assessment",
    "twin/scene",
    "candidate generation — nothing feasible",
    "execution — validation rejected",
    "execution — refused by the executor",
    "divergence",
    "dropped object",
    "step limit",
    "policy — actions refused by the filter or gate",
    "policy — no usable action",
)


def wilson(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95 % for z = 1.96)."""
    if trials <= 0:
        return (0.0, 1.0)
    p = successes / trials
    denominator = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    return (max(0.0, centre - half), min(1.0, centre + half))


def evaluator_label(record: EpisodeRecord) -> str:
    return "+".join(record.evaluators)


def setup_label(record: EpisodeRecord) -> str:
    """The configuration the episode ran under (``ag bench tasks --label``); episodes from before labels: "-"."""
    return record.setup or "-"


@dataclass(frozen=True)
class Cell:
    evaluators: str
    variant: str
    task: str
    setup: str = "-"

    @classmethod
    def of(cls, record: EpisodeRecord) -> Cell:
        return cls(evaluator_label(record), record.variant, record.task, setup_label(record))


def tally(records: list[EpisodeRecord]) -> dict[Cell, tuple[int, int]]:
    counts: dict[Cell, list[int]] = defaultdict(lambda: [0, 0])
    for record in records:
        cell = Cell.of(record)
        counts[cell][0] += record.status == "succeeded"
        counts[cell][1] += 1
    return {cell: (s, n) for cell, (s, n) in counts.items()}


def categorize(record: EpisodeRecord) -> tuple[str, int | None]:
    """The failure category of a failed episode, from its own records, and the step that shows it."""
    reason = record.reason
    last = record.steps[-1].index if record.steps else None
    rejected = [s for s in record.steps if s.validation and not s.validation.get("ok", True)]
    dropped = [s for s in rejected if str(s.validation.get("reason", "")).startswith("dropped:")]
    if "divergence" in reason:
        return "divergence", last
    if policy_name(record.variant) and "in a row refused or failed" in reason:
        # The last failed step says which: the filter, the gate or the executor refused, or the server gave nothing.
        refusals = ("filter refused", "validation rejected", "executor refused")
        if record.steps and record.steps[-1].outcome.startswith(refusals):
            return "policy — actions refused by the filter or gate", last
        return "policy — no usable action", last
    if "barren steps" in reason and "no feasible candidate" in reason:
        return "candidate generation — nothing feasible", last
    if "barren steps" in reason or "signalled completion" in reason:
        return "evaluator assessment", last
    if "/executor/" in reason:  # a remote error from the executor's keys: a safety check or the robot refused
        return "execution — refused by the executor", last
    if "twin" in reason or "TaskError" in reason or "StaleStateError" in reason:
        return "twin/scene", last
    if dropped:
        return "dropped object", dropped[-1].index
    if "step limit" in reason:
        if record.steps and len(rejected) >= 0.3 * len(record.steps):
            return "execution — validation rejected", rejected[-1].index
        return "step limit", last
    return "evaluator assessment" if "evaluator" in reason else "twin/scene", last


def _step_summaries(records: list[EpisodeRecord]) -> dict[str, float]:
    steps = [s for r in records for s in r.steps]
    if not steps:
        return {}
    totals = [s.timings_ms.get("total_ms", 0.0) / 1000 for s in steps]
    quantiles = statistics.quantiles(totals, n=10) if len(totals) >= 2 else [totals[0]] * 9
    return {
        "steps": len(steps),
        "step_s_median": round(statistics.median(totals), 3),
        "step_s_p90": round(quantiles[8], 3),
        "vlm_calls_per_step": round(statistics.mean(s.vlm_calls for s in steps), 2),
        "tokens_per_step": round(statistics.mean(s.tokens for s in steps), 1),
        "cost_usd_total": round(sum(r.cost_usd for r in records), 4),
        "steps_per_episode_median": statistics.median(len(r.steps) for r in records),
    }


def judgements(records: list[EpisodeRecord]) -> dict[str, int]:
    """How many outcomes each judge gave (world, twin, operator), and how many completed ones await a verdict."""
    counts = Counter(r.judged_by or "nobody" for r in records if r.status != "completed")
    waiting = sum(r.status == "completed" for r in records)
    return dict(sorted(counts.items())) | ({"awaiting verdict": waiting} if waiting else {})


def _median(values: list[float]) -> float | None:
    return round(float(statistics.median(values)), 2) if values else None


def results(records: list[EpisodeRecord]) -> list[dict[str, Any]]:
    """One row per (evaluators, variant, task): successes, the Wilson interval, and what a success cost."""
    successes_of: dict[Cell, list[EpisodeRecord]] = defaultdict(list)
    for record in records:
        if record.status == "succeeded":
            successes_of[Cell.of(record)].append(record)
    rows = []
    for cell, (successes, episodes) in sorted(
        tally(records).items(), key=lambda kv: (kv[0].setup, kv[0].evaluators, kv[0].variant, kv[0].task)
    ):
        low, high = wilson(successes, episodes)
        won = successes_of[cell]
        rows.append(
            {
                "task": cell.task,
                "variant": cell.variant,
                "evaluators": cell.evaluators,
                "setup": cell.setup,
                "successes": successes,
                "episodes": episodes,
                "wilson95": [round(low, 4), round(high, 4)],
                "steps_per_success_median": _median([len(r.steps) for r in won]),
                "vlm_calls_per_success_median": _median([r.vlm_calls for r in won]),
            }
        )
    return rows


def method_label(variant: str, shown: str | None = None) -> str:
    """A Table I row's name: the method, the PIVOT-style baseline, or a VLA policy (its actions through the twin's
    filter and gate, the same as the method's); ``shown``: how the variant is written (with its setup)."""
    shown = shown or variant
    name = policy_name(variant)
    if name is not None:
        return f"VLA policy {name} ({shown})"
    if variant == "pivot":
        return f"PIVOT-style ({shown})"
    return f"AntiGrounding ({shown})"


def _pct(successes: int, episodes: int) -> str:
    return f"{100 * successes / episodes:.2f}" if episodes else "–"


def markdown(records: list[EpisodeRecord], link: str = "", run: dict[str, Any] | None = None) -> str:
    counts = tally(records)
    tasks = sorted({c.task for c in counts})
    present = {c.variant for c in counts}
    # The method and its ablations in their fixed order, then the VLA policies (policy:<name>) by name.
    variants = [v for v in VARIANTS if v in present] + sorted(v for v in present if policy_name(v))
    configs = sorted({c.evaluators for c in counts})
    setups = sorted({c.setup for c in counts})
    several = len(setups) > 1  # a comparison of presets (ag bench compare): every row names its setup

    def name(setup: str, variant: str) -> str:
        return f"{variant} ({setup})" if several else variant

    lines = [
        "# AntiGrounding simulation study",
        "",
        "Simulation results: episodes on the simulated world backend (a PyBullet stand-in for the real cell with a "
        f"reality gap), evaluated by {', '.join(configs)}. The oracle evaluator is an oracle (privileged simulator "
        "state), not a VLM. These are not the paper's real-robot numbers.",
        "",
    ]
    if run:
        lines += ["## Run", "", "| | |", "|---|---|"]
        lines += [f"| {key} | `{value}` |" for key, value in run.items()]
        lines.append("")
    judged = judgements(records)
    lines += [
        "Successes count only outcomes judged in the world or by a person: "
        + ", ".join(f"{n} judged by {who}" for who, n in judged.items() if who != "awaiting verdict")
        + (f"; {judged['awaiting verdict']} completed on the twin's word alone await a verdict (not counted)"
           if judged.get("awaiting verdict") else "")
        + ".",
        "",
    ]  # fmt: skip
    for config in configs:
        main = "full" if "full" in variants else variants[0]
        # Table I compares the method with the baselines: PIVOT and the VLA policies over their own servers.
        methods = [main] + [v for v in variants if v != main and (v == "pivot" or policy_name(v))]
        lines += [
            f"## Table I shape — {', '.join(methods)}, evaluators {config} (successes / episodes per task)",
            "",
            "| Method | " + " | ".join(tasks) + " | Overall (%) |",
            "|---|" + "---|" * len(tasks) + "---|",
        ]
        for setup in setups:
            for variant in methods:
                row = [counts.get(Cell(config, variant, t, setup), (0, 0)) for t in tasks]
                total = (sum(s for s, _ in row), sum(n for _, n in row))
                if not total[1]:
                    continue
                low, high = wilson(*total)
                label = method_label(variant, name(setup, variant))
                lines.append(
                    f"| {label} | " + " | ".join(f"{s}/{n}" if n else "–" for s, n in row)
                    + f" | {_pct(*total)} [{100 * low:.0f}–{100 * high:.0f}%] |"
                )  # fmt: skip
        lines.append("")
        lines += [
            f"## Table II shape — variants × tasks, evaluators {config} (successes / episodes, Wilson 95 % interval)",
            "",
            "| Variant | " + " | ".join(tasks) + " | Overall |",
            "|---|" + "---|" * len(tasks) + "---|",
        ]
        for setup in setups:
            for variant in variants:
                cells, ks, ns = [], 0, 0
                for task in tasks:
                    s, n = counts.get(Cell(config, variant, task, setup), (0, 0))
                    ks, ns = ks + s, ns + n
                    low, high = wilson(s, n)
                    cells.append(f"{s}/{n} [{100 * low:.0f}–{100 * high:.0f}%]" if n else "–")
                if not ns:
                    continue
                low, high = wilson(ks, ns)
                lines.append(
                    f"| {name(setup, variant)} | "
                    + " | ".join(cells)
                    + f" | {ks}/{ns} ({_pct(ks, ns)}%) [{100 * low:.0f}–{100 * high:.0f}%] |"
                )
        lines.append("")
    if len(configs) > 1:
        lines += [
            "## Table III shape — evaluator sensitivity (same robot-side pipeline)",
            "",
            "| Evaluators | Successes | Overall (%) |",
            "|---|---|---|",
        ]
        for config in configs:
            s = sum(v[0] for c, v in counts.items() if c.evaluators == config)
            n = sum(v[1] for c, v in counts.items() if c.evaluators == config)
            lines.append(f"| {config} | {s}/{n} | {_pct(s, n)} |")
        lines.append("")
    rows = [r for r in results(records) if r["successes"]]
    if rows:
        lines += [
            "## Cost of a success — median steps and evaluator calls per successful episode",
            "",
            "| Evaluators | Variant | Task | Successes | Steps | Evaluator calls |",
            "|---|---|---|---|---|---|",
        ]
        lines += [
            f"| {r['evaluators']} | {name(r['setup'], r['variant'])} | {r['task']} | {r['successes']}/{r['episodes']} | "
            f"{r['steps_per_success_median']} | {r['vlm_calls_per_success_median']} |"
            for r in rows
        ]
        lines.append("")
    summary = _step_summaries(records)
    if summary:
        lines += ["## Per-step cost", "", "| measure | value |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in summary.items()]
        lines.append("")
    lines += breakdown.markdown(breakdown.breakdown(records))
    lines += mechanisms.markdown(mechanisms.mechanisms(records), several)
    lines += recovery.markdown(recovery.recovery(records), several)
    failed = [r for r in records if r.status not in ("succeeded", "completed")]
    if failed:
        categories = Counter()
        examples: dict[str, list[str]] = defaultdict(list)
        for record in failed:
            category, step = categorize(record)
            categories[category] += 1
            target = (
                f"{link}/episodes/{record.id}/steps/{step}"
                if link and step is not None
                else f"{record.id} step {step}"
            )
            examples[category].append(
                f"[{record.task} seed {record.seed} {name(setup_label(record), record.variant)}]({target})"
                if link
                else target
            )
        lines += [
            "## Failure categories (share of failed episodes)",
            "",
            "| category | share | episodes |",
            "|---|---|---|",
        ]
        for category, count in categories.most_common():
            shown = ", ".join(examples[category][:5]) + (" …" if len(examples[category]) > 5 else "")
            lines.append(
                f"| {category} | {count}/{len(failed)} ({100 * count / len(failed):.0f}%) | {shown} |"
            )
        lines.append("")
    return "\n".join(lines)


def heatmap_step(records: list[EpisodeRecord]) -> tuple[EpisodeRecord, StepRecord] | None:
    """A step worth showing as the paper's Fig. 3: the most candidates, from a successful full-variant episode."""
    best = None
    for record in sorted(records, key=lambda r: (r.status != "succeeded", r.variant != "full")):
        for step in record.steps:
            assess = [a for a in step.assessments if a.get("kind") == "assess"]
            if (
                assess
                and step.chosen is not None
                and (best is None or len(step.candidates) > len(best[1].candidates))
            ):
                best = (record, step)
        if best is not None and best[0].status == "succeeded":
            break
    return best


def plots(records: list[EpisodeRecord], out: Path) -> list[Path]:
    """The plots (success by task and variant, the Fig. 3 heatmap, the failure pie): matplotlib, the bench extra."""
    try:
        import matplotlib
    except ImportError:
        raise ConfigError(
            "the report's plots need matplotlib: pip install 'antigrounding[bench]' (deploy/install.sh does)"
        ) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    written = []
    counts = tally(records)
    tasks = sorted({c.task for c in counts})
    keys = sorted({(c.setup, c.evaluators, c.variant) for c in counts})
    figure, axis = plt.subplots(figsize=(max(6, 1.2 * len(tasks) * max(1, len(keys)) / 2), 4))
    width = 0.8 / max(1, len(keys))
    for k, (setup, config, variant) in enumerate(keys):
        rates = [counts.get(Cell(config, variant, t, setup), (0, 0)) for t in tasks]
        values = [s / n if n else 0 for s, n in rates]
        shown = f"{variant} ({config})" if setup == "-" else f"{variant} ({setup}, {config})"
        axis.bar(np.arange(len(tasks)) + k * width, values, width, label=shown)
    axis.set_xticks(np.arange(len(tasks)) + width * (len(keys) - 1) / 2, tasks, rotation=20, ha="right")
    axis.set_ylim(0, 1)
    axis.set_ylabel("success rate (simulation)")
    axis.legend(fontsize=8)
    axis.set_title("Success by task and variant (simulated world)")
    figure.tight_layout()
    path = out / "success_by_task_variant.png"
    figure.savefig(path, dpi=110)
    plt.close(figure)
    written.append(path)

    chosen = heatmap_step(records)
    if chosen is not None:
        record, step = chosen
        answer = next(a for a in step.assessments if a.get("kind") == "assess")
        views = answer["views"]
        ids = sorted({s["id"] for v in views for s in v["scores"]})
        grid = np.full((len(views) * 4, len(ids)), np.nan)
        labels = []
        for r, view in enumerate(views):
            by_id = {s["id"]: s for s in view["scores"]}
            for k, criterion in enumerate(CRITERIA):
                labels.append(f"View {view['view']} {criterion}")
                for c, cid in enumerate(ids):
                    if cid in by_id:
                        grid[4 * r + k, c] = by_id[cid][criterion]
        figure, axis = plt.subplots(figsize=(1 + 0.7 * len(ids), 0.35 * len(labels) + 1))
        image = axis.imshow(grid, cmap="Blues", vmin=1, vmax=10, aspect="auto")
        axis.set_xticks(range(len(ids)), [f"T{i}" for i in ids])
        axis.set_yticks(range(len(labels)), labels, fontsize=7)
        axis.set_title(
            f"{record.task} step {step.index}: chosen T{step.chosen} ({answer['evaluator']})", fontsize=9
        )
        figure.colorbar(image, ax=axis, fraction=0.05)
        figure.tight_layout()
        path = out / "heatmap_fig3.png"
        figure.savefig(path, dpi=110)
        plt.close(figure)
        written.append(path)

    failed = [r for r in records if r.status not in ("succeeded", "completed")]
    if failed:
        categories = Counter(categorize(r)[0] for r in failed)
        figure, axis = plt.subplots(figsize=(6, 4))
        axis.pie(
            list(categories.values()), labels=list(categories), autopct="%1.0f%%", textprops={"fontsize": 8}
        )
        axis.set_title("Categorized failures (share of failed episodes)", fontsize=9)
        path = out / "failures_pie.png"
        figure.savefig(path, dpi=110)
        plt.close(figure)
        written.append(path)
    return written


def write(
    records: list[EpisodeRecord],
    out: Path,
    link: str = "",
    run: dict[str, Any] | None = None,
    provenance: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """``report.md``, ``results.json`` and the plots in ``out``, from exactly ``records``; ``run`` says what ran,
    ``provenance`` (a comparison of several runs) what made the report and each run."""
    out.mkdir(parents=True, exist_ok=True)
    document = {
        "run": run or {},
        **({"provenance": provenance} if provenance else {}),
        "judged": judgements(records),
        "results": results(records),
        "summary": _step_summaries(records),
        "step_breakdown": breakdown.breakdown(records),
        "time_by_task": breakdown.by_task(records),
        "mechanisms": mechanisms.mechanisms(records),
        "recovery": recovery.recovery(records),
        "simulation": True,
    }
    (out / "results.json").write_text(json.dumps(document, indent=2))
    (out / "report.md").write_text(markdown(records, link, run))
    document["plots"] = [str(p) for p in plots(records, out)]
    return document
