"""``ag bench compare``: one report of several ``ag bench tasks`` runs, side by side.

    ag bench compare var/bench/<run A> var/bench/<run B> [RUN_ID@DIR ...] [--out DIR] [--json]

Each argument is a run's folder (what ``ag bench tasks`` wrote: ``results.json`` naming the run, and the store
``episodes.sqlite``), or ``RUN_ID@DIR`` for a run of a store several runs share (``--out``; its ``results.json``
names only the newest). From each store only that run's own episodes are taken, so a comparison counts exactly the
episodes of the runs it names. Every row of the report names the
configuration its run used (``--label``, default the config file's stem): the paper preset's row beside the
project's defaults. The report (``report.md``, ``results.json``, plots) goes to ``--out`` (default
``var/bench/compare-<time>``).

Each later run's seeded episodes are matched with the first run's (task, variant, evaluators, seed): the report says
how many ended the same way in the same number of steps and how many made the same decision at every step
(``records.decisions``), and names each that differs and where its decisions first differ: what a change that must not
change behaviour (a speed-up) is checked by.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from services.cli import breakdown, report
from services.cli.common import BENCH_DIR, EXIT_OK, provenance, run, tool_parser
from services.control.records import EpisodeRecord, first_difference
from services.control.store import EpisodeStore
from shared.errors import ConfigError


def run_records(argument: str) -> tuple[dict[str, Any], list[EpisodeRecord]]:
    """A run's description and its own episodes (never another run's from a shared store).

    ``argument``: a run folder (the run its ``results.json`` names), or ``RUN_ID@FOLDER``.
    """
    run_id, at, where = argument.rpartition("@")
    folder = Path(where if at else argument)
    summary = folder / "results.json"
    store_path = folder / "episodes.sqlite"
    if not store_path.exists() or (not run_id and not summary.exists()):
        raise ConfigError(
            f"{folder}: not an ag bench tasks run folder (needs results.json and episodes.sqlite)"
        )
    described: dict[str, Any] = {"run": run_id}
    if summary.exists():
        try:
            written = json.loads(summary.read_text())["run"]
        except (json.JSONDecodeError, KeyError, TypeError):
            raise ConfigError(f"{summary}: no run in it (written by an older ag bench tasks?)") from None
        if not run_id or written.get("run") == run_id:
            described = written
    run_id = described.get("run") or ""
    if not run_id:
        raise ConfigError(f"{summary}: it names no run id")
    with EpisodeStore.existing(store_path) as store:
        records = [store.require(r.id) for r in store.list(limit=10**6) if r.run == run_id]
    if not records:
        raise ConfigError(f"{folder}: the store holds no episode of run {run_id}")
    setup = described.get("setup") or (
        Path(str(described["config"])).stem if described.get("config") else records[0].setup or "-"
    )
    described["setup"] = setup
    # Episodes recorded before runs carried a label take their run's configuration name.
    return described, [r if r.setup else r.model_copy(update={"setup": setup}) for r in records]


def _episode_key(record: EpisodeRecord) -> tuple[str, str, str, int]:
    return record.task, record.variant, "+".join(record.evaluators), record.seed


def same_episodes(first: list[EpisodeRecord], later: list[EpisodeRecord]) -> dict[str, Any]:
    """The seeded episodes two runs share: how many ended alike (status and steps) and decided alike at every step,
    and each that did not, with where its decisions first differ (``records.first_difference``; None: the decisions
    agree, the ending does not)."""
    mine = {_episode_key(r): r for r in first}
    matched = [(mine[_episode_key(r)], r) for r in later if _episode_key(r) in mine]
    differing = []
    same_outcome = same_decisions = 0
    for a, b in matched:
        outcome = (a.status, len(a.steps)) == (b.status, len(b.steps))
        difference = first_difference(a.steps, b.steps)
        same_outcome += outcome
        same_decisions += difference is None
        if difference is not None or not outcome:
            differing.append(
                {
                    "episode": "/".join(str(part) for part in _episode_key(a)),
                    "outcomes": [
                        f"{a.status} in {len(a.steps)} steps",
                        f"{b.status} in {len(b.steps)} steps",
                    ],
                    "first_difference": difference,
                }
            )
    return {
        "matched": len(matched),
        "same_outcome": same_outcome,
        "same_decisions": same_decisions,
        "differing": differing,
    }


def main(argv: list[str], prog: str = "ag bench compare") -> int:
    parser = tool_parser(prog, __doc__)
    parser.add_argument("runs", nargs="+", help="run folders written by ag bench tasks, or RUN_ID@FOLDER")
    parser.add_argument("--out", help="folder for the combined report (default: var/bench/compare-<time>)")
    parser.add_argument("--json", action="store_true", help='print {"results": [...], ...} as JSON on stdout')
    args = parser.parse_args(argv)

    def body() -> int:
        described: list[dict[str, Any]] = []
        records: list[EpisodeRecord] = []
        per_run: list[list[EpisodeRecord]] = []
        for argument in args.runs:
            about, mine = run_records(argument)
            described.append(about)
            per_run.append(mine)
            records += mine
        out = Path(args.out) if args.out else BENCH_DIR / ("compare-" + time.strftime("%Y%m%d-%H%M%S"))
        runs = {
            f"run {k + 1}": f"{d['run']} ({d['setup']}): {d.get('command', '')}".rstrip(": ")
            for k, d in enumerate(described)
        }
        # What made this report: the comparison itself (its command and checkout), and every run's own command and
        # commit, so each figure can be traced to the code that produced it (docs/results.md).
        made_by = {
            **provenance("ag bench compare", argv),
            "runs": [
                {
                    key: d.get(key)
                    for key in (
                        "run",
                        "setup",
                        "command",
                        "commit",
                        "dirty",
                        "machine",
                        "wall_s",
                        "episodes_s",
                        "cpu_s",
                        "load_average_start",
                        "load_average_end",
                    )
                }
                # each run's own step breakdown: the merged one in the report mixes the runs
                | {"step_breakdown": breakdown.breakdown(mine)}
                for d, mine in zip(described, per_run, strict=True)
            ],
        }
        document = report.write(records, out, run=runs, provenance=made_by)
        if len(per_run) > 1:
            compared = {
                f"run {k + 1} against run 1": same_episodes(per_run[0], later)
                for k, later in enumerate(per_run[1:], start=1)
            }
            document["same_episodes"] = compared
            (out / "results.json").write_text(json.dumps(document, indent=2))
            with (out / "report.md").open("a") as text:
                text.write(_same_episodes_markdown(compared))
        if args.json:
            print(json.dumps({"results": document["results"], "out": str(out), "episodes": len(records)}))
        else:
            print((out / "report.md").read_text())
        return EXIT_OK

    return run(prog, body)


def _same_episodes_markdown(compared: dict[str, dict[str, Any]]) -> str:
    lines = [
        "",
        "## The same seeded episodes",
        "",
        "| | matched | same outcome and steps | same decisions |",
        "|---|---|---|---|",
    ]
    for name, c in compared.items():
        lines.append(f"| {name} | {c['matched']} | {c['same_outcome']} | {c['same_decisions']} |")
    for name, c in compared.items():
        for d in c["differing"]:
            lines.append(
                f"- {name}: {d['episode']} ({d['outcomes'][0]} / {d['outcomes'][1]}), decisions first differ: "
                f"{d['first_difference']}"
            )
    return "\n".join(lines) + "\n"
