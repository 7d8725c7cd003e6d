"""``ag bench api``: the REST API under dashboard-like load while an episode runs.

    ag bench api [--listeners 100] [--pollers 50] [--seconds 30] [--task sponge_stacking] [--seed 2]
                 [--client raw|httpx] [--json]

Starts every service as ``ag up`` does, starts one episode through ``POST /episodes``, then opens ``--listeners``
server-sent-event streams on it (``GET /episodes/{id}/events``, as many dashboards would) and runs ``--pollers``
clients that request ``GET /episodes/{id}`` back to back for ``--seconds`` (or until the episode ends). Printed: the
latency of those requests (p50, p99, max, ms) as each client measured it, from its request's first byte written to
the response's last byte read; requests per second, errors, the events each listener received, and the episode's
own median step time during the load with its status: the load must not slow the episode down (``--listeners 0
--pollers 0`` runs the episode alone, the reference). Also what each side cost during the load: the control
process's CPU (per request served, the event streams and the episode loop included), the generator's, each one's
event-loop thread's time on a CPU and time waiting for one (/proc schedstat: on shared cores the latency is mostly
that wait), how late the generator's own loop ran (its share of a latency), and the load average before and after.
The clients are light keep-alive HTTP/1.1 connections over asyncio streams (``http_load.py``); ``--client httpx``
uses one httpx pool instead, whose own cost on two cores is most of what it measures. The target on a 2-core
machine with 100 listeners and 50 pollers: p99 ≤ 250 ms and no errors (exit 1 where it is missed).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from services.cli.bench.http_load import HTTPLoadError, LoopLag, RawConnection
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


def _cpu_s(pid: int) -> float:
    """CPU time (user + system) of a process so far, from /proc: what it cost, whatever the machine's load."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _own_cpu_s() -> float:
    times = os.times()
    return times.user + times.system


def _sched_s(pid: int) -> tuple[float, float] | None:
    """A process's main thread (its event loop): seconds on a CPU and seconds runnable but waiting for one, from
    /proc's schedstat (None where the kernel does not keep it). The waiting is the machine's other work."""
    try:
        ran, waited, _ = Path(f"/proc/{pid}/task/{pid}/schedstat").read_text().split()
    except (OSError, ValueError):
        return None
    return int(ran) / 1e9, int(waited) / 1e9


def _sched_delta(before: tuple[float, float] | None, after: tuple[float, float] | None) -> dict[str, float]:
    if before is None or after is None:
        return {}
    return {"ran_s": round(after[0] - before[0], 2), "waited_for_cpu_s": round(after[1] - before[1], 2)}


async def _listen_httpx(client: httpx.AsyncClient, path: str, stop: asyncio.Event, counts: list[int]) -> None:
    events = 0
    try:
        async with client.stream("GET", path) as response:
            async for line in response.aiter_lines():
                events += line.startswith("event: ")
                if stop.is_set():
                    break
    except httpx.HTTPError:
        events = -1  # a broken stream counts as an error
    finally:  # also when cancelled at the end of the load: the events seen still count
        counts.append(events)


async def _poll_httpx(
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


async def _listen_raw(host: str, port: int, path: str, stop: asyncio.Event, counts: list[int]) -> None:
    seen = [0]
    try:
        async with await RawConnection.open(host, port) as conn:
            await conn.stream_events(path, stop, seen)
    except (OSError, HTTPLoadError, asyncio.IncompleteReadError, ValueError):
        seen[0] = -1  # a broken stream counts as an error
    finally:  # also when cancelled at the end of the load: the events seen still count
        counts.append(seen[0])


async def _poll_raw(
    host: str, port: int, path: str, stop: asyncio.Event, latencies: list[float], errors: list[str]
) -> None:
    conn: RawConnection | None = None
    while not stop.is_set():
        started = time.perf_counter()
        try:
            if conn is None:  # a new connection's handshake is part of the request that needed it
                conn = await RawConnection.open(host, port)
            status, _ = await conn.get(path)
            if status != 200:
                errors.append(f"{status}")
        except (OSError, HTTPLoadError, asyncio.IncompleteReadError, ValueError) as exc:
            errors.append(type(exc).__name__)
            if conn is not None:
                conn.close()
            conn = None
        latencies.append((time.perf_counter() - started) * 1000)
    if conn is not None:
        conn.close()


def _load(
    args: argparse.Namespace, client: httpx.AsyncClient, base: str, episode: str, state: dict[str, Any]
) -> list[asyncio.Task[None]]:
    """The listeners' and the pollers' tasks, with the chosen client."""
    stop, counts, latencies, errors = state["stop"], state["counts"], state["latencies"], state["errors"]
    events, resource = f"/episodes/{episode}/events", f"/episodes/{episode}"
    if args.client == "httpx":
        listen = [_listen_httpx(client, events, stop, counts) for _ in range(args.listeners)]
        poll = [_poll_httpx(client, resource, stop, latencies, errors) for _ in range(args.pollers)]
    else:
        url = httpx.URL(base)
        host, port = url.host, url.port or 80
        listen = [_listen_raw(host, port, events, stop, counts) for _ in range(args.listeners)]
        poll = [_poll_raw(host, port, resource, stop, latencies, errors) for _ in range(args.pollers)]
    state["listeners"] = [asyncio.create_task(c) for c in listen]
    return [asyncio.create_task(c) for c in poll]


def _percentile(ordered: list[float], q: float) -> float | None:
    return round(ordered[int(q * (len(ordered) - 1))], 1) if ordered else None


async def _measure(args: argparse.Namespace, base: str, control_pid: int | None) -> dict[str, Any]:
    # httpx's pool (one for the whole load with --client httpx) must hold every listener and poller at once.
    limits = httpx.Limits(max_connections=args.listeners + args.pollers + 10)
    async with httpx.AsyncClient(base_url=base, timeout=60.0, limits=limits) as client:
        response = await client.post("/episodes", json={"task": args.task, "seed": args.seed})
        if response.status_code != 201:
            raise AGError(f"POST /episodes answered {response.status_code}: {response.text}")
        episode = response.json()["id"]
        state: dict[str, Any] = {"stop": asyncio.Event(), "counts": [], "latencies": [], "errors": []}
        stop: asyncio.Event = state["stop"]
        lag = LoopLag()
        lag_task = asyncio.create_task(lag.run(stop))
        load_before = os.getloadavg()
        cpu_before = (_own_cpu_s(), _cpu_s(control_pid) if control_pid else None)
        sched_before = (_sched_s(os.getpid()), _sched_s(control_pid) if control_pid else None)
        pollers = _load(args, client, base, episode, state)
        started = time.monotonic()
        status = "running"
        while time.monotonic() - started < args.seconds and status in ("pending", "running"):
            await asyncio.sleep(0.5)
            status = (await client.get(f"/episodes/{episode}")).json()["status"]
        elapsed = time.monotonic() - started
        stop.set()
        await asyncio.gather(*pollers, lag_task)
        cpu_after = (_own_cpu_s(), _cpu_s(control_pid) if control_pid else None)
        sched_after = (_sched_s(os.getpid()), _sched_s(control_pid) if control_pid else None)
        load_after = os.getloadavg()
        for listener in state["listeners"]:
            listener.cancel()
        await asyncio.gather(*state["listeners"], return_exceptions=True)
        overview = (await client.get(f"/episodes/{episode}")).json()
        steps = (await client.get(f"/episodes/{episode}/steps", params={"limit": 1000})).json()
    latencies, counts = sorted(state["latencies"]), state["counts"]
    lags = sorted(lag.lags_ms)
    step_times = [s["total_ms"] / 1000 for s in steps]
    control_cpu = None if cpu_before[1] is None else cpu_after[1] - cpu_before[1]  # type: ignore[operator]
    return {
        "client": args.client,
        "get_episode_p50_ms": _percentile(latencies, 0.5),
        "get_episode_p99_ms": _percentile(latencies, 0.99),
        "get_episode_max_ms": round(latencies[-1], 1) if latencies else None,
        "requests": len(latencies),
        "requests_per_s": round(len(latencies) / max(elapsed, 1e-9), 1),
        "errors": len(state["errors"]),
        "listeners": args.listeners,
        "pollers": args.pollers,
        "events_per_listener_median": statistics.median(counts) if counts else 0,
        "broken_streams": sum(c < 0 for c in counts),
        "seconds": round(elapsed, 1),
        # What each side cost during the load (CPU seconds, whatever else ran): the control process (the API,
        # the event streams and the episode loop together) and this load generator; and how late the generator's
        # own event loop ran, the part of a latency above that is queueing in the client, not the server; and how
        # long each side's event-loop thread ran and how long it was ready to run but waited for a CPU.
        "control_cpu_s": None if control_cpu is None else round(control_cpu, 2),
        "control_cpu_ms_per_request": None
        if control_cpu is None or not latencies
        else round(control_cpu * 1000 / len(latencies), 2),
        "control_loop_thread": _sched_delta(sched_before[1], sched_after[1]),
        "generator_cpu_s": round(cpu_after[0] - cpu_before[0], 2),
        "generator_loop_thread": _sched_delta(sched_before[0], sched_after[0]),
        "generator_loop_lag_p50_ms": _percentile(lags, 0.5),
        "generator_loop_lag_p99_ms": _percentile(lags, 0.99),
        "episode_status": overview["status"],
        "episode_steps": len(steps),
        "step_s_median": round(statistics.median(step_times), 3) if step_times else None,
        "response_bytes": len(httpx.Response(200, json=overview).content),
        "machine": f"{os.cpu_count()} cores",
        "loadavg_1m": [round(load_before[0], 2), round(load_after[0], 2)],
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
            control = next((c for c in supervisor.children if c.service == "control"), None)
            pid = control.process.pid if control is not None and control.process is not None else None
            return await _measure(args, f"http://{config.control.host}:{port}", pid)
        finally:
            await supervisor.stop()


def main(argv: list[str], prog: str = "ag bench api") -> int:
    parser = tool_parser(prog, __doc__)
    add_config_args(parser)
    parser.add_argument("--listeners", type=int, default=100, help="server-sent-event streams on the episode")
    parser.add_argument(
        "--pollers",
        type=int,
        default=50,
        help="clients polling GET /episodes/{id} (0 with --listeners 0: no load, the episode's own step time)",
    )
    parser.add_argument("--seconds", type=float, default=30.0, help="how long the load runs (at most)")
    parser.add_argument("--task", default="sponge_stacking", help="the episode's task")
    parser.add_argument("--seed", type=int, default=2, help="its reset seed")
    parser.add_argument("--no-render", action="store_true", help="oracle only: no views rendered")
    parser.add_argument(
        "--client",
        choices=("raw", "httpx"),
        default="raw",
        help="raw: keep-alive HTTP/1.1 over asyncio streams (light); httpx: one httpx pool (the generator saturates)",
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    args = parser.parse_args(argv)
    if args.listeners < 0 or args.pollers < 0 or not 1 <= args.seconds <= 600:
        parser.error("--listeners >= 0, --pollers >= 0, --seconds 1..600")

    def body() -> int:
        tasks.load_task(args.task)
        result = asyncio.run(_run(args))
        print_result(result, args.json)
        if args.pollers == 0:  # the reference run: nothing was measured against the target
            return EXIT_OK
        met = (result["get_episode_p99_ms"] or math.inf) <= P99_TARGET_MS and result["errors"] == 0
        return EXIT_OK if met else EXIT_FAILED

    return run(prog, body)
