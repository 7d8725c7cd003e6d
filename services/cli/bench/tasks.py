"""``ag bench tasks``: seeded episodes over tasks, variants and evaluator configurations, and the report.

    ag bench tasks --tasks all --variants full,svt,mvecw,vgtg,rcrm,pivot --episodes 10 --seed 0 \\
        [--evaluators oracle,a,a+b] [--workers 2] [--join CELL,...] [--no-render] [--json] [--out DIR] [--label NAME]
    ag bench tasks --variants full,pivot,policy:pi05 ...    VLA policies of [[policies]] beside the method
    ag bench tasks ... --estimate [--json]                  calls, tokens and cost per evaluator; starts nothing
    ag bench tasks ... --max-cost-usd X                     a budget of the run's evaluator cost (RunBudget)

Every run has a run id (``<UTC time>-<random>``) and, by default, a folder of its own, ``var/bench/<run id>``
(``var/bench/latest`` points at the newest); with ``--out DIR`` several runs may share a store, and each report
counts only its own run's episodes. The same command twice gives the same per-episode outcomes: every episode is
seeded (its reset, its proposals, the oracle's perception) and independent of which cell runs it.

Each worker is a cell of its own: twin, executor (simulated world), fusion, the evaluators (and render workers
unless ``--no-render``) as separate processes under a cell name of their own, all meeting on one Zenoh hub. The
driver runs the control service's own episode loop (``EpisodeRunner``) for one episode per cell at a time, records
everything in ``DIR/episodes.sqlite`` and writes the report (``report.md``, ``results.json``, plots) from that store.
Cells on other hosts join with ``--join NAME``: start them there with ``ag up --set cell='"NAME"'`` pointed at the
same Zenoh network. Results are simulation results; with the oracle they are an oracle study.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.cli import report
from services.cli.bench.estimate import describe, estimate
from services.cli.common import (
    BENCH_DIR,
    EXIT_OK,
    add_config_args,
    load_average,
    provenance,
    run,
    task_list,
    tool_parser,
)
from services.cli.supervisor import Supervisor
from services.control.episode import EpisodeRunner
from services.control.records import EpisodeRecord
from services.control.store import EpisodeStore
from shared import keys, tasks
from shared.bus import Bus, free_tcp_port
from shared.config import ZenohSettings
from shared.errors import AGError, ConfigError
from shared.messages import POLICY_PREFIX, VARIANTS, HealthRequest, policy_name
from shared.settings.project import ProjectConfig, load_project_config


def new_run_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S", time.gmtime()) + "-" + uuid.uuid4().hex[:4]


@dataclass(frozen=True)
class Job:
    task: str
    variant: str
    evaluators: tuple[str, ...]
    seed: int


def plan(args: argparse.Namespace, config: ProjectConfig) -> list[Job]:
    names = task_list(args.tasks)  # a clear error for an unknown task, before anything starts
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    policies = {p.name: p for p in config.policies}
    known = [*VARIANTS, *(f"{POLICY_PREFIX}{name}" for name in policies)]
    bad = [v for v in variants if v not in known]
    if bad:
        raise ConfigError(
            f"--variants: unknown {bad} (known: {', '.join(known)}; policy:<name> needs a [[policies]] entry)"
        )
    if args.no_render:
        seeing = [v for v in variants if (name := policy_name(v)) and policies[name].cameras]
        if seeing:
            raise ConfigError(f"--no-render: {seeing} observe camera views, which need the render workers")
    configured = {e.name for e in config.evaluators}
    setups = []
    for item in (args.evaluators or "+".join(sorted(configured))).split(","):
        members = tuple(m.strip() for m in item.split("+") if m.strip())
        unknown = [m for m in members if m not in configured]
        if not members or unknown:
            raise ConfigError(
                f"--evaluators: {item!r} names unconfigured evaluators {unknown} (configured: {sorted(configured)})"
            )
        setups.append(members)
    return [
        Job(task, variant, setup, args.seed + k)
        for setup in setups
        for variant in variants
        for task in names
        for k in range(args.episodes)
    ]


class RunBudget:
    """``--max-cost-usd``: the run's budget of the evaluators' cost (their price tables). An episode starts only while
    some is left and runs with what is left as its ``[control] max_cost_usd`` (the config's, when smaller), so it
    ends, failed and naming the budget, before a step past it; then no episode starts and ``stopped`` says why.
    With several cells each running episode may spend what was left when it started."""

    def __init__(self, limit: float | None) -> None:
        self.limit, self.spent, self.stopped = limit, 0.0, ""

    def episode_config(self, config: ProjectConfig) -> ProjectConfig | None:
        """``config`` with the episode's share of the budget, or None when the budget is spent."""
        if self.limit is None:
            return config
        left = self.limit - self.spent
        if left <= 0:
            return None
        own = config.control.max_cost_usd
        cap = left if own is None else min(own, left)
        return config.model_copy(update={"control": config.control.model_copy(update={"max_cost_usd": cap})})

    def stop(self, waiting: int) -> None:
        self.stopped = self.stopped or (
            f"run cost budget of {self.limit:g} USD reached ({self.spent:.4f} USD spent): {waiting} episodes not "
            "started"
        )


class Progress:
    def __init__(self, total: int) -> None:
        self.total, self.done, self.succeeded, self.started = total, 0, 0, time.monotonic()
        self.tty = sys.stderr.isatty()

    def update(self, record: EpisodeRecord) -> None:
        self.done += 1
        self.succeeded += record.status == "succeeded"
        elapsed = time.monotonic() - self.started
        left = elapsed / self.done * (self.total - self.done)
        filled = round(30 * self.done / self.total)
        line = (
            f"[{'#' * filled}{'.' * (30 - filled)}] {self.done}/{self.total} episodes, {self.succeeded} succeeded, "
            f"{elapsed / 60:.1f} min, ~{left / 60:.1f} min left"
        )
        print(("\r" + line) if self.tty else line, end="" if self.tty else "\n", file=sys.stderr, flush=True)


async def _run(args: argparse.Namespace, run_id: str, out: Path) -> dict[str, Any]:
    began = time.monotonic()
    hub_endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    common = [f'zenoh.connect=["{hub_endpoint}"]', 'log_level="warning"', *args.set]
    if args.no_render:
        common.append("fusion.render=false")
    base, path = load_project_config(args.config, common)
    jobs = plan(args, base)
    random.Random(args.seed).shuffle(jobs)  # mix tasks over cells: no cell gets all the slow ones
    described = {
        "run": run_id,
        **provenance("ag bench tasks", args.argv),
        "config": str(path),
        "setup": args.label or path.stem,
        "episodes": len(jobs),
        "machine": f"{os.cpu_count()} cores",
        "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        # What else the cores did: timings mean little without it (1, 5, 15 minutes).
        "load_average_start": load_average(),
    }
    services = ("twin", "executor", "evaluator", "fusion") + (() if args.no_render else ("render",))
    if base.resync_enabled:
        services += ("perception",)  # the observed poses the twin re-registers from
    cells: list[tuple[ProjectConfig, Supervisor | None]] = []
    with EpisodeStore(out / "episodes.sqlite") as store:
        hub = await Bus.connect(ZenohSettings(mode="peer", connect=[], listen=[hub_endpoint]), "bench")
        try:
            for k in range(args.workers):
                name = f"bench{k}-{uuid.uuid4().hex[:4]}"
                overrides = [*common, f'cell="{name}"', "render.workers=1"]
                config, _ = load_project_config(path, overrides)
                supervisor = Supervisor(
                    config, path.resolve(), overrides, services=services, listen_hub=False
                )
                cells.append((config, supervisor))
                await supervisor.start()
            for name in [n.strip() for n in (args.join or "").split(",") if n.strip()]:
                config, _ = load_project_config(path, [*common, f'cell="{name}"'])
                cells.append((config, None))
            for _, supervisor in cells:
                if supervisor is not None:
                    await supervisor.wait_ready(180)
            print(
                f"run {run_id}: {len(jobs)} episodes on {len(cells)} cells -> {out}",
                file=sys.stderr,
                flush=True,
            )
            queue: asyncio.Queue[Job] = asyncio.Queue()
            for job in jobs:
                queue.put_nowait(job)
            progress = Progress(len(jobs))
            budget = RunBudget(args.max_cost_usd)
            episodes_began = time.monotonic()
            await asyncio.gather(
                *(
                    _worker(config, queue, store, progress, args.backend, run_id, described["setup"], budget)
                    for config, _ in cells
                )
            )
            print(file=sys.stderr)
            # The run's wall time, and that of its episodes alone (the cells' start and stop left out).
            described["episodes_s"] = round(time.monotonic() - episodes_began, 1)
            described["cpu_s"] = _cpu_seconds([s for _, s in cells if s is not None])
            if budget.stopped:
                described["stopped"] = budget.stopped
                print(f"run {run_id}: {budget.stopped}", file=sys.stderr, flush=True)
        finally:
            for _, supervisor in cells:
                if supervisor is not None:
                    await supervisor.stop()
            await hub.close()
        mine = [r.id for r in store.list(limit=10**6) if r.run == run_id]
        records = [store.require(i) for i in mine]
    described["wall_s"] = round(time.monotonic() - began, 1)
    described["load_average_end"] = load_average()
    document = report.write(records, out, run=described)
    document["out"] = str(out)
    document["episodes"] = len(records)
    document["machine"] = described["machine"]
    document["commit"] = described.get("commit")
    document["stopped"] = described.get("stopped", "")
    return document


def _cpu_seconds(supervisors: list[Supervisor]) -> dict[str, float]:
    """CPU seconds each service's processes used over the run (all cells together), and this process's own (the
    episode loops: control), before anything stops: what the run's time went to."""
    used: dict[str, float] = {}
    for supervisor in supervisors:
        for service, seconds in supervisor.cpu_seconds().items():
            used[service] = used.get(service, 0.0) + seconds
    own = os.times()
    used["control"] = own.user + own.system
    return {service: round(seconds, 1) for service, seconds in sorted(used.items(), key=lambda kv: -kv[1])}


async def _worker(
    config: ProjectConfig,
    queue: asyncio.Queue[Job],
    store: EpisodeStore,
    progress: Progress,
    backend: str,
    run_id: str,
    setup: str,
    budget: RunBudget,
) -> None:
    bus = await Bus.connect(config.zenoh.model_copy(update={"listen": ["tcp/127.0.0.1:0"]}), config.cell)
    try:
        await _reachable(bus, config)
        while not queue.empty():
            episode_config = budget.episode_config(config)
            if episode_config is None:
                budget.stop(queue.qsize())
                break
            job = queue.get_nowait()
            task = tasks.load_task(job.task)
            record = EpisodeRecord(
                id=uuid.uuid4().hex[:12],
                task=job.task,
                instruction=task.instruction,
                seed=job.seed,
                variant=job.variant,  # type: ignore[arg-type]
                evaluators=list(job.evaluators),
                backend=backend,
                status="pending",
                created_at=time.time(),
                run=run_id,
                setup=setup,
            )
            store.save_episode(record)
            runner = EpisodeRunner(bus, episode_config, store, record, store.save_event)
            record = await runner.run()
            budget.spent += record.cost_usd
            progress.update(record)
    finally:
        await bus.close()


async def _reachable(bus: Bus, config: ProjectConfig, timeout: float = 60.0) -> None:
    """Wait until this session reaches the cell's services: a fresh session needs a moment to learn the routes."""
    wanted = [
        ("twin", config.twin.instance),
        ("fusion", config.fusion.instance),
        ("executor", config.executor.instance),
        *[("evaluator", e.name) for e in config.evaluators],
    ]
    deadline = time.monotonic() + timeout
    for service, instance in wanted:
        endpoint = keys.health(service)
        while True:
            try:
                await bus.request(endpoint.key(config.cell, instance), endpoint, HealthRequest(), timeout=2.0)
                break
            except AGError:
                if time.monotonic() > deadline:
                    raise AGError(f"cell {config.cell}: {service}/{instance} is not reachable") from None
                await asyncio.sleep(0.2)


def main(argv: list[str], prog: str = "ag bench tasks") -> int:
    parser = tool_parser(prog, __doc__)
    add_config_args(parser)
    parser.add_argument("--tasks", default="all", help="comma-separated task names, or all")
    parser.add_argument(
        "--variants",
        default="full",
        help=f"comma-separated: {','.join(VARIANTS)}, or policy:<name> of a [[policies]] entry",
    )
    parser.add_argument(
        "--episodes", type=int, default=10, help="episodes per task, variant and evaluator setup"
    )
    parser.add_argument("--seed", type=int, default=0, help="first reset seed (episode k uses seed + k)")
    parser.add_argument("--evaluators", help="setups: comma-separated, members joined by + (e.g. a,b,a+b)")
    parser.add_argument(
        "--workers", type=int, default=max(1, os.cpu_count() or 1), help="local cells to start"
    )
    parser.add_argument(
        "--join", help="cells already running elsewhere on the Zenoh network, comma-separated"
    )
    parser.add_argument(
        "--backend", default="sim", help="executor backend of every episode (sim: simulated world)"
    )
    parser.add_argument("--no-render", action="store_true", help="oracle studies only: no views are rendered")
    parser.add_argument(
        "--out", help="folder for the store, report.md, results.json and plots (default: var/bench/<run id>)"
    )
    parser.add_argument(
        "--label",
        help="the configuration's name in reports (default: the config file's stem, e.g. paper, study); "
        "ag bench compare shows runs side by side by it",
    )
    parser.add_argument("--json", action="store_true", help='print {"results": [...], ...} as JSON on stdout')
    parser.add_argument(
        "--max-cost-usd",
        type=float,
        metavar="X",
        help="the run's budget of the evaluators' cost: episodes run with what is left as their [control] "
        "max_cost_usd, and none starts once it is spent (the report's run table says so)",
    )
    parser.add_argument(
        "--estimate",
        action="store_true",
        help="print the run's expected calls, tokens and cost per evaluator (and their upper bound) and start "
        "nothing (services/cli/bench/estimate.py)",
    )
    args = parser.parse_args(argv)
    args.argv = list(argv)
    if args.max_cost_usd is not None and not args.max_cost_usd > 0:
        parser.error("--max-cost-usd must be a positive number of USD")
    if args.episodes < 1 or args.workers < 0 or (args.workers == 0 and not args.join):
        parser.error("--episodes must be >= 1, and there must be at least one cell (--workers or --join)")

    def body() -> int:
        if args.estimate:
            config, _ = load_project_config(args.config, args.set)
            steps_from = Path(args.out) if args.out else BENCH_DIR / "latest"
            rows = estimate(config, plan(args, config), steps_from / "episodes.sqlite")
            print(json.dumps(rows) if args.json else describe(rows))
            return EXIT_OK
        run_id = new_run_id()
        out = Path(args.out) if args.out else BENCH_DIR / run_id
        document = asyncio.run(_run(args, run_id, out))
        if not args.out:
            latest = BENCH_DIR / "latest"
            latest.unlink(missing_ok=True)
            latest.symlink_to(run_id)
        if args.json:
            keep = (
                "run",
                "results",
                "out",
                "summary",
                "step_breakdown",
                "time_by_task",
                "episodes",
                "commit",
                "stopped",
            )
            print(json.dumps({key: document[key] for key in keep}))
        else:
            print(Path(document["out"], "report.md").read_text())
        return EXIT_OK

    return run(prog, body)
