"""``ag bench episode``: one seeded episode's wall time, the serial loop against plan-ahead.

    ag bench episode --task sponge_stacking --seed 0 --vlm-latency 1.0 [--evaluators 1] [--no-render] --json

Runs the same seeded episode twice, each on a system of its own (every service a process, ``ag up``'s supervisor):
serially (``control.plan_ahead=false``: plan, validate, execute, then the next step) and with plan-ahead (step k+1's
filter, renders and decision while the robot executes step k). The simulated robot runs in real time
(``executor.sim.realtime``: a segment takes its time law's duration, as on the UR5e), and the oracle evaluators
answer after ``--vlm-latency`` seconds, standing in for a VLM. Prints:

    serial_s, pipelined_s  the episodes' step spans (first step started to episode finished), seconds
    bound_s                over the pipelined run's steps, sum of max(plan, execute): plan = the step's own time
                           (filter, decision, validation; not its wait for the previous step), execute = its
                           segment's execution; what perfect overlap would give
    steps                  steps of the pipelined run that count (discarded ones do not)
    same_decisions         whether both runs decided the same at every step (``records.decisions``: the state
                           planned from, every proposal, the choice, validation, execution, re-registration)
    first_difference       where they first differ (null when they do not)
    discarded              steps planned ahead on a state the robot did not reach (never validated or executed)
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import httpx

from services.cli.common import (
    EXIT_OK,
    add_config_args,
    load_average,
    load_config,
    print_result,
    provenance,
    run,
    tool_parser,
)
from services.cli.supervisor import Supervisor
from services.control.records import EpisodeRecord, StepRecord, first_difference
from services.control.store import EpisodeStore
from shared import tasks
from shared.bus import free_tcp_port
from shared.errors import AGError

TIMEOUT_S = 1800.0


def _overrides(args: argparse.Namespace, store: Path, plan_ahead: bool) -> list[str]:
    latency = args.vlm_latency
    tables = ", ".join(
        f'{{name = "o{k}", provider = "oracle", seed = {k}, latency_s = {latency}, timeout_s = {latency * 4 + 10}}}'
        for k in range(1, args.evaluators + 1)
    )
    return [
        f"evaluators=[{tables}]",
        f'zenoh.connect=["tcp/127.0.0.1:{free_tcp_port()}"]',
        f"control.port={free_tcp_port()}",
        f'control.store="{store}"',
        f"control.plan_ahead={'true' if plan_ahead else 'false'}",
        "executor.sim.realtime=true",
        f"fusion.render={'false' if args.no_render else 'true'}",
        f"fusion.timeout_s={latency * 30 + 60}",
        'log_level="warning"',
    ]


async def _episode(args: argparse.Namespace, folder: Path, plan_ahead: bool) -> tuple[EpisodeRecord, float]:
    """One episode on a system of its own; the record and its step span in seconds."""
    store = folder / ("pipelined.sqlite" if plan_ahead else "serial.sqlite")
    overrides = _overrides(args, store, plan_ahead)
    config, path = load_config(args, overrides)
    supervisor = Supervisor(config, path.resolve(), overrides)
    await supervisor.start()
    try:
        await supervisor.wait_ready(120)
        port = await supervisor.control_port()
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
            response = await client.post("/episodes", json={"task": args.task, "seed": args.seed})
            if response.status_code != 201:
                raise AGError(f"the episode did not start: {response.status_code} {response.text}")
            episode = response.json()["id"]
            loop = asyncio.get_running_loop()
            deadline = loop.time() + TIMEOUT_S
            while (await client.get(f"/episodes/{episode}")).json()["status"] in ("pending", "running"):
                if loop.time() > deadline:
                    raise AGError(f"episode {episode} did not end within {TIMEOUT_S:.0f} s")
                await asyncio.sleep(0.5)
    finally:
        await supervisor.stop()
    with EpisodeStore.existing(store) as episodes:
        record = episodes.require(episode)
        events = episodes.events(episode)
    first = min(e.time for e in events if e.kind == "step_started")
    last = max(e.time for e in events if e.kind == "finished")
    label = "plan-ahead" if plan_ahead else "serial"
    print(f"{label}: {record.status} in {len(record.steps)} steps, {last - first:.1f} s", file=sys.stderr)
    return record, last - first


def _plan_execute_s(steps: list[StepRecord], serial: bool) -> list[tuple[float, float]]:
    """(plan, execute) seconds per counted step: plan is the step's own time without its wait for the robot (and,
    serially, without its own execution)."""
    rows = []
    for step in steps:
        if step.outcome.startswith("discarded"):
            continue
        execute = step.timings_ms.get("execute_ms", 0.0)
        own = step.timings_ms.get("total_ms", 0.0) - step.timings_ms.get("wait_ms", 0.0)
        if serial:  # the serial loop's step time includes its execution
            own -= execute
        rows.append((own / 1000, execute / 1000))
    return rows


async def _measure(args: argparse.Namespace) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="ag-bench-episode-") as tmp:
        serial, serial_s = await _episode(args, Path(tmp), plan_ahead=False)
        pipelined, pipelined_s = await _episode(args, Path(tmp), plan_ahead=True)
    rows = _plan_execute_s(pipelined.steps, serial=False)
    bound_s = sum(max(plan, execute) for plan, execute in rows)
    counted = [s for s in pipelined.steps if not s.outcome.startswith("discarded")]
    difference = first_difference(serial.steps, pipelined.steps, ("serially", "planned ahead"))
    return {
        "serial_s": round(serial_s, 2),
        "pipelined_s": round(pipelined_s, 2),
        "bound_s": round(bound_s, 2),
        "steps": len(counted),
        "same_decisions": difference is None,
        "first_difference": difference,
        "discarded": len(pipelined.steps) - len(counted),
        "plan_s": round(sum(plan for plan, _ in rows), 2),
        "execute_s": round(sum(execute for _, execute in rows), 2),
        "pipelined_over_bound": round(pipelined_s / bound_s, 3) if bound_s else None,
        "pipelined_over_serial": round(pipelined_s / serial_s, 3) if serial_s else None,
        "serial_status": serial.status,
        "pipelined_status": pipelined.status,
        "task": args.task,
        "seed": args.seed,
        "vlm_latency_s": args.vlm_latency,
        "evaluators": args.evaluators,
        "render": not args.no_render,
        "machine": f"{os.cpu_count()} cores",
    }


def main(argv: list[str], prog: str = "ag bench episode") -> int:
    parser = tool_parser(prog, __doc__)
    add_config_args(parser)
    parser.add_argument("--task", default="sponge_stacking", help="the task of the episode")
    parser.add_argument("--seed", type=int, default=0, help="its reset seed")
    parser.add_argument("--vlm-latency", type=float, default=1.0, help="seconds each evaluator call takes")
    parser.add_argument("--evaluators", type=int, default=1, help="oracle evaluators standing in for VLMs")
    parser.add_argument("--no-render", action="store_true", help="no views rendered (the oracle needs none)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    args = parser.parse_args(argv)
    if not (1 <= args.evaluators <= 8 and args.vlm_latency >= 0 and args.seed >= 0):
        parser.error("--evaluators must be 1..8, --vlm-latency >= 0, --seed >= 0")

    def body() -> int:
        tasks.load_task(args.task)
        result = asyncio.run(_measure(args))
        # what made the figure: the command and the checkout, as every bench names them (docs/results.md)
        result.update(provenance("ag bench episode", argv), loadavg=load_average())
        print_result(result, args.json)
        return EXIT_OK

    return run(prog, body)
