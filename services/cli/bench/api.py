"""``ag bench api``: the REST API under dashboard-like load while an episode runs.

    ag bench api [--listeners 100] [--pollers 50] [--seconds 30] [--task sponge_stacking] [--seed 2] [--json]

Starts every service as ``ag up`` does, starts one episode through ``POST /episodes``, then opens ``--listeners``
server-sent-event streams on it (``GET /episodes/{id}/events``, as many dashboards would) and runs ``--pollers``
clients that request ``GET /episodes/{id}`` back to back for ``--seconds`` (or until the episode ends). Printed: the
latency of those requests (p50, p99, max, ms), requests per second, errors, the events each listener received, and
the episode's own median step time during the load with its status: the load must not slow the episode down. The
target on a 2-core machine with 100 listeners and 50 pollers: p99 ≤ 250 ms and no errors.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from services.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    add_config_args,
    load_config,
    print_result,
    run,
    tool_parser,
)
from services.cli.supervisor import Supervisor
from shared import tasks
from shared.bus import free_tcp_port
from shared.errors import AGError

P99_TARGET_MS = 250.0


async def _listen(client: httpx.AsyncClient, path: str, stop: asyncio.Event, counts: list[int]) -> None:
    events = 0
    try:
        async with client.stream("GET", path) as response:
            async for line in response.aiter_lines():
                events += line.startswith("event: ")
                if stop.is_set():
                    break
    except httpx.HTTPError:
        events = -1  # a broken stream counts as an error
    counts.append(events)


async def _poll(
    client: httpx.AsyncClient, path: str, stop: asyncio.Event, latencies: list[float], errors: list[str]
) -> None:
    while not stop.is_set():
        started = time.perf_counter()
        try:
            response = await client.get(path)
            if response.status_code != 200:
                errors.append(f"{response.status_code}")
        except httpx.HTTPError as exc:
            errors.append(type(exc).__name__)
        latencies.append((time.perf_counter() - started) * 1000)


async def _measure(args: argparse.Namespace, base: str) -> dict[str, Any]:
    limits = httpx.Limits(max_connections=args.listeners + args.pollers + 10)
    async with httpx.AsyncClient(base_url=base, timeout=60.0, limits=limits) as client:
        response = await client.post("/episodes", json={"task": args.task, "seed": args.seed})
        if response.status_code != 201:
            raise AGError(f"POST /episodes answered {response.status_code}: {response.text}")
        episode = response.json()["id"]
        stop = asyncio.Event()
        counts: list[int] = []
        latencies: list[float] = []
        errors: list[str] = []
        listeners = [
            asyncio.create_task(_listen(client, f"/episodes/{episode}/events", stop, counts))
            for _ in range(args.listeners)
        ]
        pollers = [
            asyncio.create_task(_poll(client, f"/episodes/{episode}", stop, latencies, errors))
            for _ in range(args.pollers)
        ]
        started = time.monotonic()
        status = "running"
        while time.monotonic() - started < args.seconds and status in ("pending", "running"):
            await asyncio.sleep(0.5)
            status = (await client.get(f"/episodes/{episode}")).json()["status"]
        elapsed = time.monotonic() - started
        stop.set()
        await asyncio.gather(*pollers)
        for listener in listeners:
            listener.cancel()
        await asyncio.gather(*listeners, return_exceptions=True)
        overview = (await client.get(f"/episodes/{episode}")).json()
        steps = (await client.get(f"/episodes/{episode}/steps", params={"limit": 1000})).json()
    ordered = sorted(latencies)
    step_times = [s["total_ms"] / 1000 for s in steps]
    return {
        "get_episode_p50_ms": round(statistics.median(ordered), 1) if ordered else None,
        "get_episode_p99_ms": round(ordered[int(0.99 * (len(ordered) - 1))], 1) if ordered else None,
        "get_episode_max_ms": round(ordered[-1], 1) if ordered else None,
        "requests": len(latencies),
        "requests_per_s": round(len(latencies) / max(elapsed, 1e-9), 1),
        "errors": len(errors),
        "listeners": args.listeners,
        "pollers": args.pollers,
        "events_per_listener_median": statistics.median(counts) if counts else 0,
        "broken_streams": sum(c < 0 for c in counts),
        "seconds": round(elapsed, 1),
        "episode_status": overview["status"],
        "episode_steps": len(steps),
        "step_s_median": round(statistics.median(step_times), 3) if step_times else None,
        "response_bytes": len(httpx.Response(200, json=overview).content),
        "machine": f"{os.cpu_count()} cores",
    }


async def _run(args: argparse.Namespace) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="ag-bench-api-") as tmp:
        overrides = [
            f'zenoh.connect=["tcp/127.0.0.1:{free_tcp_port()}"]',
            f"control.port={free_tcp_port()}",
            f'control.store="{Path(tmp) / "episodes.sqlite"}"',
            'log_level="warning"',
            *(["fusion.render=false"] if args.no_render else []),
        ]
        config, path = load_config(args, overrides)
        supervisor = Supervisor(config, path.resolve(), [*overrides, *args.set])
        await supervisor.start()
        try:
            await supervisor.wait_ready(120)
            port = await supervisor.control_port()
            return await _measure(args, f"http://{config.control.host}:{port}")
        finally:
            await supervisor.stop()


def main(argv: list[str], prog: str = "ag bench api") -> int:
    parser = tool_parser(prog, __doc__)
    add_config_args(parser)
    parser.add_argument("--listeners", type=int, default=100, help="server-sent-event streams on the episode")
    parser.add_argument("--pollers", type=int, default=50, help="clients polling GET /episodes/{id}")
    parser.add_argument("--seconds", type=float, default=30.0, help="how long the load runs (at most)")
    parser.add_argument("--task", default="sponge_stacking", help="the episode's task")
    parser.add_argument("--seed", type=int, default=2, help="its reset seed")
    parser.add_argument("--no-render", action="store_true", help="oracle only: no views rendered")
    parser.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    args = parser.parse_args(argv)
    if args.listeners < 0 or args.pollers < 1 or not 1 <= args.seconds <= 600:
        parser.error("--listeners >= 0, --pollers >= 1, --seconds 1..600")

    def body() -> int:
        tasks.load_task(args.task)
        result = asyncio.run(_run(args))
        print_result(result, args.json)
        met = (result["get_episode_p99_ms"] or 0) <= P99_TARGET_MS and result["errors"] == 0
        return EXIT_OK if met else EXIT_FAILED

    return run(prog, body)
