"""Where a step's time goes: the stages of a planning step, from what the step records carry (``timings_ms``, the
re-registration record, the evaluators' answers), as medians over a study's steps.

Each stage is measured where it happens: the twin reports its filter and validation time and the executor its own
(``elapsed_ms`` of their replies), fusion its render, ranking, assessment and fusion rounds, every evaluator answer
its own latency, the twin its wait for perception frames; control times the proposals, the store writes and every
round trip. A hop is a round trip less the time its server reports: the Zenoh transport both ways, the messages'
encoding and decoding, and a wait for a free core (on two busy cores that is most of it).

The stages overlap where the loop overlaps them: with plan-ahead a step's ``wait`` (for the robot executing the step
before, and the re-registration after it) runs while that step executes, so the stages do not add up to ``total``;
the oracle's answers are computed inside the fusion rounds (``oracle`` is the evaluators' part of ``rank`` and
``assess``).
"""

from __future__ import annotations

import statistics
from collections.abc import Callable
from typing import Any

from services.control.records import EpisodeRecord, StepRecord

# (stage, what it is) in the order of a step
STAGES: tuple[tuple[str, str], ...] = (
    ("propose", "sampling the proposals (control)"),
    ("filter", "the twin's whole-segment filter (its own time)"),
    ("render", "fusion: the views rendered"),
    ("rank", "fusion: the per-view ranking round (Eq. 1), evaluator calls included"),
    ("assess", "fusion: the assessment round (Eq. 2-3), evaluator calls included"),
    ("fuse", "fusion: Eq. 2-3, 7 on the answers"),
    (
        "oracle",
        "the evaluators' own time: per round (ranking, assessment) its slowest answer, queueing included",
    ),
    ("validate", "the twin's physics validation (its own time)"),
    ("execute", "the executor's execution of the segment (its own time: the world's physics)"),
    ("resync_wait", "re-registration: the twin waiting for perception frames"),
    ("resync", "re-registration: the twin's whole time on it (the wait included)"),
    ("store", "the episode store's writes (images, the step's saves but its last)"),
    (
        "hops",
        "Zenoh hops: round trips less the servers' own time (filter, decide, validate, execute, resync)",
    ),
    ("wait", "plan-ahead: waiting for the robot and the re-registration after it (overlaps the above)"),
    ("total", "the step's wall time"),
)


def _timing(key: str) -> Callable[[StepRecord], float | None]:
    return lambda step: step.timings_ms.get(key)


def _hop(round_trip: str, server: str) -> Callable[[StepRecord], float | None]:
    def hop(step: StepRecord) -> float | None:
        if round_trip not in step.timings_ms or server not in step.timings_ms:
            return None
        return max(0.0, step.timings_ms[round_trip] - step.timings_ms[server])

    return hop


def _oracle(step: StepRecord) -> float | None:
    """The evaluators' time on the step's critical path: per round (the ranking questions, the assessment), its
    slowest answer. An answer's latency runs from its arrival to its reply, so it holds the wait behind the same
    evaluator's other questions of the round: the slowest is the round's work on that evaluator."""
    rounds: dict[str, float] = {}
    for answer in step.assessments:
        if "latency_ms" in answer:
            kind = str(answer.get("kind", ""))
            rounds[kind] = max(rounds.get(kind, 0.0), float(answer["latency_ms"]))
    return sum(rounds.values()) if rounds else None


def _resync(key: str) -> Callable[[StepRecord], float | None]:
    def of(step: StepRecord) -> float | None:
        value = (step.resync or {}).get(key)
        return None if value is None else float(value)

    return of


def _hops(step: StepRecord) -> float | None:
    parts = [
        _hop("filter_ms", "filter.twin_ms")(step),
        _hop("decide_ms", "decide.total_ms")(step),
        _hop("validate_ms", "validate.twin_ms")(step),
        _hop("execute_ms", "execute.executor_ms")(step),
    ]
    resync = step.resync or {}
    if "round_trip_ms" in resync and "twin_ms" in resync:
        parts.append(max(0.0, float(resync["round_trip_ms"]) - float(resync["twin_ms"])))
    known = [p for p in parts if p is not None]
    return sum(known) if known else None


MEASURES: dict[str, Callable[[StepRecord], float | None]] = {
    "propose": _timing("propose_ms"),
    "filter": _timing("filter.twin_ms"),
    "render": _timing("decide.render_ms"),
    "rank": _timing("decide.rank_ms"),
    "assess": _timing("decide.assess_ms"),
    "fuse": _timing("decide.fuse_ms"),
    "oracle": _oracle,
    "validate": _timing("validate.twin_ms"),
    "execute": _timing("execute.executor_ms"),
    "resync_wait": _resync("waited_ms"),
    "resync": _resync("twin_ms"),
    "store": _timing("store_ms"),
    "hops": _hops,
    "wait": _timing("wait_ms"),
    "total": _timing("total_ms"),
}


def breakdown(records: list[EpisodeRecord]) -> dict[str, dict[str, Any]]:
    """Per stage: the median over the steps that had it (ms), the mean over every counted step (ms: what it adds
    to an average step), and how many steps had it. Discarded (planned-ahead) steps do not count; they would halve
    every stage a re-registration discards."""
    steps = [s for r in records for s in r.steps if not s.outcome.startswith("discarded")]
    out: dict[str, dict[str, Any]] = {}
    for stage, _ in STAGES:
        values = [v for v in (MEASURES[stage](s) for s in steps) if v is not None]
        if not values:
            continue
        out[stage] = {
            "median_ms": round(statistics.median(values), 2),
            "mean_ms": round(sum(values) / len(steps), 2),
            "steps": len(values),
        }
    return out


def by_task(records: list[EpisodeRecord]) -> dict[str, dict[str, Any]]:
    """Per task: its episodes and counted steps, and the seconds its steps took in all (``step_s``), of which the
    executor's execution (``execute_s``) and the twin's validation (``validate_s``), both the worlds' physics. The
    steps of one task run one after another, so ``step_s`` is how long the task held its cell; which tasks a study's
    time goes to (plan-ahead overlaps execution with the next step, so the parts may add up to more)."""
    out: dict[str, dict[str, Any]] = {}
    for record in records:
        row = out.setdefault(
            record.task, {"episodes": 0, "steps": 0, "step_s": 0.0, "execute_s": 0.0, "validate_s": 0.0}
        )
        row["episodes"] += 1
        for step in record.steps:
            if step.outcome.startswith("discarded"):
                continue
            row["steps"] += 1
            for key, timing in (
                ("step_s", "total_ms"),
                ("execute_s", "execute.executor_ms"),
                ("validate_s", "validate.twin_ms"),
            ):
                row[key] += step.timings_ms.get(timing, 0.0) / 1000
    for row in out.values():
        for key in ("step_s", "execute_s", "validate_s"):
            row[key] = round(row[key], 2)
    return dict(sorted(out.items()))


def markdown(table: dict[str, dict[str, Any]]) -> list[str]:
    """The breakdown as a report section (nothing when no step carried timings)."""
    if not table:
        return []
    lines = [
        "## Where a step's time goes",
        "",
        "Medians over the steps that had each stage; the mean is over every counted step. Stages overlap where the "
        "loop overlaps them (plan-ahead's wait runs during the step before's execution), so they do not add up to "
        "the total (services/cli/breakdown.py).",
        "",
        "| stage | median ms | mean ms per step | steps | what |",
        "|---|---|---|---|---|",
    ]
    for stage, what in STAGES:
        if stage in table:
            row = table[stage]
            lines.append(f"| {stage} | {row['median_ms']} | {row['mean_ms']} | {row['steps']} | {what} |")
    lines.append("")
    return lines
