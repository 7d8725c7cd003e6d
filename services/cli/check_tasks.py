"""``ag check-tasks``: run every task's scripted reference solution over seeds and count the successes.

    ag check-tasks [--seeds 20] [--start 0] [--task NAME ...] [--jobs 1] [--json] [--require 0.95]

Each seed resets the task in a fresh in-process twin (``DigitalTwin``, no Zenoh), runs the reference solution
(``services.cli.reference``: only filter and validate, as the control loop uses them) and judges the task's success
predicate on the twin's committed state. ``--json`` prints ``{"<task>": {"successes": k, "seeds": n}, ...}`` on
stdout; otherwise one line per task, and one per failed seed with its reason. The exit status is 1 when some task
succeeds on fewer than ``--require`` of its seeds, 2 on bad input (an unknown task, a bad flag).
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor

from services.cli.common import EXIT_FAILED, EXIT_OK, add_config_args, load_config, run, tool_parser
from services.cli.reference import solve
from services.twin.twin import DigitalTwin
from shared import tasks
from shared.errors import AGError
from shared.settings.twin import TwinConfig

_SECRET = b"check-tasks-only-" + b"0" * 16  # tokens issued here are never verified by anyone


def run_seeds(
    task: str, seeds: list[int], config: TwinConfig | None = None
) -> list[tuple[int, bool, str, float]]:
    """(seed, success, detail, seconds) for each seed, in one twin (``[twin]`` settings ``config``)."""
    twin = DigitalTwin(config or TwinConfig(), "check", _SECRET)
    results = []
    try:
        for seed in seeds:
            started = time.perf_counter()
            try:
                run = solve(twin, task, seed, episode_id=f"check-{task}-{seed}")
                results.append((seed, run.success, run.detail, time.perf_counter() - started))
            except AGError as exc:
                results.append((seed, False, f"{type(exc).__name__}: {exc}", time.perf_counter() - started))
    finally:
        twin.close()
    return results


def main(argv: list[str] | None = None, prog: str = "ag check-tasks") -> int:
    parser = tool_parser(prog, __doc__)
    parser.add_argument("--seeds", type=int, default=20, help="seeds per task (default 20)")
    parser.add_argument("--start", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--task", action="append", default=[], help="only this task (repeatable)")
    parser.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument("--json", action="store_true", help='print {"<task>": {"successes": k, "seeds": n}}')
    parser.add_argument(
        "--require", type=float, default=0.95, help="exit 1 if a task succeeds on fewer than this share"
    )
    add_config_args(parser)
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.jobs < 1 or not 0 <= args.require <= 1:
        parser.error("--seeds and --jobs must be >= 1, --require within 0..1")
    return run(prog, lambda: _check(args))


def _check(args: argparse.Namespace) -> int:
    twin = load_config(args)[0].twin
    names = args.task or tasks.task_names()
    for name in names:
        tasks.load_task(name)  # an unknown or broken task is bad input: one line naming it
    seeds = list(range(args.start, args.start + args.seeds))
    # Split every task's seeds into chunks so that several workers share a slow task.
    chunks = [(name, seeds[k :: args.jobs]) for name in names for k in range(min(args.jobs, len(seeds)))]
    results: dict[str, list[tuple[int, bool, str, float]]] = {name: [] for name in names}
    if args.jobs == 1:
        for name, chunk in chunks:
            results[name] += run_seeds(name, chunk, twin)
    else:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            futures = [(name, pool.submit(run_seeds, name, chunk, twin)) for name, chunk in chunks]
            for name, future in futures:
                results[name] += future.result()
    summary = {name: {"successes": sum(r[1] for r in rs), "seeds": len(rs)} for name, rs in results.items()}
    if args.json:
        print(json.dumps(summary))
    else:
        for name, rs in results.items():
            seconds = sum(r[3] for r in rs) / max(1, len(rs))
            print(f"{name:<22} {summary[name]['successes']:>3}/{len(rs)}  ({seconds:.1f} s per seed)")
            for seed, ok, detail, _ in sorted(rs):
                if not ok:
                    print(f"    seed {seed}: {detail}")
    failing = [n for n, s in summary.items() if s["successes"] < args.require * s["seeds"]]
    return EXIT_FAILED if failing else EXIT_OK
