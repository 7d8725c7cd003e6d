"""What a benchmark run will ask and cost, per evaluator, before anything starts (``ag bench tasks --estimate``).

For every planned episode and every evaluator of its setup:

- calls per step from the protocol and the config (``calls_per_step``): the full method and the ablations that
  rank views ask every view (``eager``; ``lazy``: the active ones, a lower bound) and then one assessment per
  speculated set; AG-MVECW asks one view; the PIVOT-style baseline one per round (``[planner] pivot_iterations``);
  a VLA policy asks no evaluator;
- steps: the task's step budget (``[planner] max_steps`` a ceiling over it) for the upper bound; the expected count
  is the mean steps of the finished episodes of the same task and variant in the store the estimate is given
  (``--out DIR``'s, else ``var/bench/latest``'s), else the budget too (``steps_from`` says which);
- tokens per call: the evaluator's ``tokens_per_call``, else the mean of the calls its response cache recorded for
  its model (``tokens_from``), else unknown (no tokens, no cost);
- cost: its price table (none: unknown; the oracle costs nothing).

The upper bound is every episode at its full step budget with every speculation missed (one more assessment a step).
Re-asks are in neither: a question cut off or invalid is asked again, up to three calls, at the measured rate only
when the cache's calls include them.
"""

from __future__ import annotations

import json
import statistics
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.control.planner import step_budget
from services.control.store import EpisodeStore
from shared import tasks
from shared.cameras import load_views
from shared.config import resolve_path
from shared.messages import policy_name
from shared.settings.evaluator import OpenAIEvaluatorConfig, OracleEvaluatorConfig
from shared.settings.project import ProjectConfig


def calls_per_step(config: ProjectConfig) -> tuple[int, int]:
    """One evaluator's (ranking, assessment) calls in a step of the full method: every view ranked (``eager``;
    ``lazy`` ranks the active ones first, a lower bound), then the assessment of each speculated set (1 without
    speculation; a missed speculation asks once more)."""
    fusion = config.fusion
    views = len(load_views(resolve_path(config.render.views_file)))
    ranked = views if fusion.unused_views == "eager" else fusion.active_views
    return ranked, (fusion.speculate_sets if fusion.speculate else 1)


def variant_calls(config: ProjectConfig, variant: str) -> tuple[int, int]:
    """(expected, upper) calls one evaluator answers in a step of ``variant``."""
    if policy_name(variant):
        return 0, 0
    if variant == "mvecw":  # one canonical view: no ranking, no speculation
        return 1, 1
    if variant == "pivot":
        rounds = config.planner.pivot_iterations
        return rounds, rounds
    ranked, assessed = calls_per_step(config)
    missed = 1 if config.fusion.speculate else 0
    return ranked + assessed, ranked + assessed + missed


@dataclass
class Tokens:
    prompt: float
    completion: float
    source: str


def tokens_per_call(spec: Any) -> Tokens | None:
    """The evaluator's configured tokens per call, else the mean of what its response cache recorded, else None."""
    if isinstance(spec, OracleEvaluatorConfig):
        return Tokens(0.0, 0.0, "oracle")
    assert isinstance(spec, OpenAIEvaluatorConfig)
    if spec.tokens_per_call is not None:
        return Tokens(spec.tokens_per_call.prompt, spec.tokens_per_call.completion, "config")
    prompt, completion = [], []
    for path in resolve_path(spec.cache_dir).glob("??/*.json"):
        try:
            entry = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue  # a corrupt entry is a miss for the cache too
        response = entry.get("response") if isinstance(entry, dict) else None
        if (
            entry.get("provider") == spec.provider
            and entry.get("model") == spec.model
            and isinstance(response, dict)
        ):
            prompt.append(int(response.get("prompt_tokens", 0)))
            completion.append(int(response.get("completion_tokens", 0)))
    if not prompt:
        return None
    source = f"cache ({len(prompt)} calls in {spec.cache_dir})"
    return Tokens(statistics.fmean(prompt), statistics.fmean(completion), source)


def measured_steps(store_path: Path | None) -> tuple[dict[tuple[str, str], float], str]:
    """Mean steps of the finished episodes per (task, variant) in the store, and where they came from."""
    if store_path is None or not store_path.is_file():
        return {}, ""
    steps: dict[tuple[str, str], list[int]] = defaultdict(list)
    with EpisodeStore.existing(store_path) as store:
        for record in store.list(limit=10**6):
            if record.status in ("succeeded", "failed", "completed"):
                steps[(record.task, record.variant)].append(store.step_count(record.id))
    return {key: statistics.fmean(values) for key, values in steps.items()}, str(store_path)


def estimate(config: ProjectConfig, jobs: list[Any], store_path: Path | None) -> dict[str, Any]:
    """Per evaluator: calls, input and output tokens, cost (expected and upper), and what each number rests on."""
    measured, store = measured_steps(store_path)
    totals: dict[str, dict[str, Any]] = {}
    for job in jobs:
        budget = step_budget(config.planner, tasks.load_task(job.task).max_steps)
        expected_steps = min(budget, measured.get((job.task, job.variant), budget))
        per_step, per_step_upper = variant_calls(config, job.variant)
        for name in job.evaluators:
            entry = totals.setdefault(name, {"calls": 0.0, "calls_upper": 0, "steps_from": set()})
            entry["calls"] += expected_steps * per_step
            entry["calls_upper"] += budget * per_step_upper
            entry["steps_from"].add(store if (job.task, job.variant) in measured else "budget")
    out: dict[str, Any] = {}
    for name, entry in totals.items():
        spec = config.evaluator(name)
        tokens = tokens_per_call(spec)
        calls, upper = round(entry["calls"]), entry["calls_upper"]
        row: dict[str, Any] = {
            "calls": calls,
            "input_tokens": None,
            "output_tokens": None,
            "cost_usd": None,
            "cost_usd_upper": None,
            "calls_upper": upper,
            "tokens_per_call": None
            if tokens is None
            else {"prompt": tokens.prompt, "completion": tokens.completion},
            "tokens_from": None if tokens is None else tokens.source,
            "steps_from": sorted(entry["steps_from"]),
        }
        if tokens is not None:
            row["input_tokens"], row["output_tokens"] = (
                round(calls * tokens.prompt),
                round(calls * tokens.completion),
            )
            price = getattr(spec, "price", None)
            if isinstance(spec, OracleEvaluatorConfig):
                row["cost_usd"] = row["cost_usd_upper"] = 0.0
            elif price is not None:
                row["cost_usd"] = round(price.cost(row["input_tokens"], row["output_tokens"]), 4)
                upper_in, upper_out = round(upper * tokens.prompt), round(upper * tokens.completion)
                row["cost_usd_upper"] = round(price.cost(upper_in, upper_out), 4)
        out[name] = row
    return out


def describe(rows: dict[str, Any]) -> str:
    lines = []
    for name, row in rows.items():
        cost = "unknown" if row["cost_usd"] is None else f"{row['cost_usd']:.2f} USD"
        upper = "unknown" if row["cost_usd_upper"] is None else f"{row['cost_usd_upper']:.2f} USD"
        tokens = (
            "tokens per call unknown (set tokens_per_call from ag vlm probe, or record a run with its cache)"
            if row["tokens_from"] is None
            else f"{row['input_tokens']} input and {row['output_tokens']} output tokens ({row['tokens_from']})"
        )
        lines.append(
            f"{name}: {row['calls']} calls (at most {row['calls_upper']}), {tokens}; cost {cost}, at most {upper}; "
            f"steps from {', '.join(row['steps_from'])}"
        )
    return "\n".join(lines)
