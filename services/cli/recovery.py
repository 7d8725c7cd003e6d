"""How a study's episodes recovered instead of ending (issue 30): a table of the report (``report.md``, "Recovery")
and ``results.json``'s ``recovery``, per cell (setup, evaluators, variant, task), from the step records:

- ``false_completions``: episodes that ended on a completion the world does not confirm (the simulated world judged
  the task not achieved when the evaluators said it was);
- ``bound_halts``: episodes halted by re-registration's safety bound (a body seen past it that the robot had not
  touched, or one held);
- the completion check (``[control] confirm_completion``): checks by verdict (``confirmed``, ``refused``,
  ``unanswered``, ``halted``) and their evaluator calls, in all and per episode;
- ``tipped``: bodies re-registered past the bound because the robot touched them (``Correction.tipped``), and
  ``regrasps``: the loop going back to grasp one;
- ``regressions``: steps on which most evaluators saw an earlier stage's result undone (``[control]
  stage_regression``) and the loop went back there.

Every count is read from what the episodes recorded; none depends on the evaluator being the oracle.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

from services.cli.mechanisms import cell_columns, cells
from services.control.records import EpisodeRecord

FALSE_COMPLETION = "signalled completion but the task is not achieved"
BOUND_HALT = "re-registration refused"
VERDICTS = ("confirmed", "refused", "unanswered", "halted")


def recovery(records: list[EpisodeRecord]) -> list[dict[str, Any]]:
    """One row per cell (see the module's docstring)."""
    rows = []
    for cell, episodes in cells(records):
        checks = [s.confirmation for r in episodes for s in r.steps if s.confirmation]
        verdicts = Counter(c.get("verdict") for c in checks)
        calls = sum(int(c.get("calls", 0)) for c in checks)
        corrections = [c for r in episodes for s in r.steps for c in (s.resync or {}).get("corrections", [])]
        rows.append(
            {
                **cell_columns(cell, episodes),
                "false_completions": sum(FALSE_COMPLETION in (r.reason or "") for r in episodes),
                "bound_halts": sum(BOUND_HALT in (r.reason or "") for r in episodes),
                **{f"checks_{v}": verdicts.get(v, 0) for v in VERDICTS},
                "check_calls": calls,
                "check_calls_per_episode": round(calls / len(episodes), 3) if episodes else 0.0,
                "tipped": sum(bool(c.get("tipped")) for c in corrections),
                "regrasps": sum(bool((s.resync or {}).get("regrasp")) for r in episodes for s in r.steps),
                "regressions": sum(
                    s.outcome.startswith("stage regressed") for r in episodes for s in r.steps
                ),
            }
        )
    return rows


def totals(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The counts of ``recovery`` summed over every cell."""
    keys = [k for k in (rows[0] if rows else {}) if isinstance(rows[0][k], int)]
    summed: dict[str, Any] = {k: sum(r[k] for r in rows) for k in keys}
    summed["check_calls_per_episode"] = (
        round(summed["check_calls"] / summed["episodes"], 3) if summed.get("episodes") else 0.0
    )
    return summed


def markdown(rows: list[dict[str, Any]], several_setups: bool) -> list[str]:
    """The report's "Recovery" section (empty when nothing of it happened)."""
    counted = (
        "false_completions",
        "bound_halts",
        *(f"checks_{v}" for v in VERDICTS),
        "tipped",
        "regressions",
    )
    rows = [r for r in rows if any(r[k] for k in counted)]
    if not rows:
        return []
    lines = [
        "## Recovery — completions checked, bodies re-registered, stages gone back to",
        "",
        "Per cell: episodes that ended on a completion the world does not confirm, episodes halted by "
        "re-registration's safety bound, completion checks by verdict and their evaluator calls per episode, bodies "
        "the robot knocked over taken where seen (and grasped again), steps that went back to an earlier stage "
        "(services/cli/recovery.py).",
        "",
        "| Variant | Task | successes | false completions | bound halts | checks confirmed / refused / unanswered "
        "| check calls per episode | tipped (regrasps) | stage regressions |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        variant = f"{r['variant']} ({r['setup']})" if several_setups else r["variant"]
        lines.append(
            f"| {variant} | {r['task']} | {r['successes']}/{r['episodes']} | {r['false_completions']} | "
            f"{r['bound_halts']} | {r['checks_confirmed']} / {r['checks_refused']} / {r['checks_unanswered']} | "
            f"{r['check_calls_per_episode']} | {r['tipped']} ({r['regrasps']}) | {r['regressions']} |"
        )
    lines.append("")
    return lines
