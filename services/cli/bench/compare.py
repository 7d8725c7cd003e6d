"""``ag bench compare``: one report of several ``ag bench tasks`` runs, side by side.

    ag bench compare var/bench/<run A> var/bench/<run B> [RUN_ID@DIR ...] [--out DIR] [--json]

Each argument is a run's folder (what ``ag bench tasks`` wrote: ``results.json`` naming the run, and the store
``episodes.sqlite``), or ``RUN_ID@DIR`` for a run of a store several runs share (``--out``; its ``results.json``
names only the newest). From each store only that run's own episodes are taken, so a comparison counts exactly the
episodes of the runs it names. Every row of the report names the
configuration its run used (``--label``, default the config file's stem): the paper preset's row beside the
project's defaults. The report (``report.md``, ``results.json``, plots) goes to ``--out`` (default
``var/bench/compare-<time>``).
"""

from __future__ import annotations

import json
import shlex
import time
from pathlib import Path
from typing import Any

from services.cli import report
from services.cli.common import BENCH_DIR, EXIT_OK, run, source_revision, tool_parser
from services.control.records import EpisodeRecord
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


def main(argv: list[str], prog: str = "ag bench compare") -> int:
    parser = tool_parser(prog, __doc__)
    parser.add_argument("runs", nargs="+", help="run folders written by ag bench tasks, or RUN_ID@FOLDER")
    parser.add_argument("--out", help="folder for the combined report (default: var/bench/compare-<time>)")
    parser.add_argument("--json", action="store_true", help='print {"results": [...], ...} as JSON on stdout')
    args = parser.parse_args(argv)

    def body() -> int:
        described: list[dict[str, Any]] = []
        records: list[EpisodeRecord] = []
        for argument in args.runs:
            about, mine = run_records(argument)
            described.append(about)
            records += mine
        out = Path(args.out) if args.out else BENCH_DIR / ("compare-" + time.strftime("%Y%m%d-%H%M%S"))
        runs = {
            f"run {k + 1}": f"{d['run']} ({d['setup']}): {d.get('command', '')}".rstrip(": ")
            for k, d in enumerate(described)
        }
        # What made this report: the comparison itself (its command and checkout), and every run's own command and
        # commit, so each figure can be traced to the code that produced it (docs/results.md).
        provenance = {
            "command": "ag bench compare " + shlex.join(argv),
            **source_revision(),
            "runs": [
                {
                    key: d.get(key)
                    for key in ("run", "setup", "command", "commit", "dirty", "machine", "wall_s")
                }
                for d in described
            ],
        }
        document = report.write(records, out, run=runs, provenance=provenance)
        if args.json:
            print(json.dumps({"results": document["results"], "out": str(out), "episodes": len(records)}))
        else:
            print((out / "report.md").read_text())
        return EXIT_OK

    return run(prog, body)
