"""The ``ag`` command: run the whole system on one machine, and the tools around it.

    ag up   [--config FILE] [--port 8080] [--set KEY=VALUE ...]   every service as its own process, until Ctrl+C
    ag demo [--task T] [--seed S] [--variant V] [...]             ag up + one episode through the REST API
    ag tasks                                                      the tasks and their instructions

``ag up`` is the one-machine equivalent of ``docker compose up``: it plays the Zenoh router's part (it listens on
the endpoints the services dial, ``[zenoh] connect``), starts twin, executor, fusion, control, one evaluator worker
per configured evaluator and the render workers, waits until every one has announced itself, and on SIGINT/SIGTERM
stops them all (SIGTERM, then SIGKILL after a grace period). Children also stop by themselves if ``ag`` dies.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import importlib
import importlib.util
import logging
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from services.config import ProjectConfig, load_project_config
from shared import keys, tasks
from shared.bus import Bus
from shared.config import ZenohSettings
from shared.errors import AGError, ConfigError
from shared.logging import setup_logging
from shared.messages import HealthRequest
from shared.service import PARENT_ENV
from shared.tokens import new_secret

log = logging.getLogger("ag")
GRACE_S = 10.0
RESTARTABLE = ("render", "evaluator", "fusion")
MAX_RESTARTS = 5
RESTART_DELAY_S = 0.5
# The demo's default seed. Not every seed succeeds: with the oracle, 9 of seeds 0-9 do (seed 0 runs out of steps
# in the placement); seed 2 finishes in about 35 steps, which makes a demo of reasonable length.
DEMO_SEED = 2
_LOCAL = ("tcp/127.0.0.1:", "tcp/localhost:", "tcp/[::1]:", "unixsock-stream/")


@dataclass
class Child:
    service: str
    instance: str
    args: list[str]
    env: dict[str, str]
    process: asyncio.subprocess.Process | None = None
    exited: int | None = None
    ready: bool = False
    ready_once: bool = False  # announced itself at least once (a child failing at start is not restarted)
    restarts: int = field(default=0)


class Supervisor:
    """Starts, watches and stops the services of one cell as child processes."""

    def __init__(
        self,
        config: ProjectConfig,
        config_path: Path,
        overrides: list[str],
        services: tuple[str, ...] = ("twin", "executor", "render", "evaluator", "fusion", "control"),
        listen_hub: bool = True,
    ) -> None:
        self.config = config
        self.config_path = config_path
        self.overrides = overrides
        self.services = services  # which of the cell's services to start (a benchmark cell needs no control)
        self.listen_hub = listen_hub
        self.children: list[Child] = []
        self.hub: Bus | None = None
        self._watchers: list[asyncio.Task[None]] = []
        self.stopping = False
        self.secret = os.environ.get(config.security.token_secret_env) or new_secret()

    def plan(self) -> list[Child]:
        c = self.config
        workers = c.render.workers or os.cpu_count() or 1
        layout = [
            ("twin", c.twin.instance),
            ("executor", c.executor.instance),
            *[("render", f"w{k}") for k in range(workers)],
            *[("evaluator", e.name) for e in c.evaluators],
            ("fusion", c.fusion.instance),
            ("control", c.control.instance),
        ]
        base_env = {k: v for k, v in os.environ.items() if k != c.security.token_secret_env}
        base_env[PARENT_ENV] = str(os.getpid())
        children = []
        for service, instance in layout:
            if service not in self.services:
                continue
            env = dict(base_env)
            if service in ("twin", "executor"):  # the only holders of the token secret
                env[c.security.token_secret_env] = self.secret
            args = [
                sys.executable,
                "-m",
                f"services.{service}",
                "--config",
                str(self.config_path),
                "--instance",
                instance,
            ]
            for item in self.overrides:
                args += ["--set", item]
            children.append(Child(service, instance, args, env))
        return children

    async def start(self) -> None:
        hub_endpoints = [e for e in self.config.zenoh.connect if e.startswith(_LOCAL)]
        if self.config.zenoh.mode == "peer" and hub_endpoints and self.listen_hub:
            hub = ZenohSettings(mode="peer", connect=[], listen=hub_endpoints, multicast_scouting=False)
            try:
                self.hub = await Bus.connect(hub, self.config.cell)
            except Exception as exc:
                raise ConfigError(
                    f"cannot listen on {hub_endpoints} for the services to meet ({exc}); is another `ag up` running? "
                    "pick other endpoints with --set 'zenoh.connect=[\"tcp/127.0.0.1:PORT\"]'"
                ) from None
        else:
            # Services dial a router elsewhere: join it to watch them come up.
            self.hub = await Bus.connect(
                self.config.zenoh.model_copy(update={"listen": []}), self.config.cell
            )
        self.hub.watch_alive(None, self._on_alive)
        self.children = self.plan()
        for child in self.children:
            await self._spawn(child)

    async def _spawn(self, child: Child) -> None:
        # Services never write results to stdout; native libraries do (pybullet, EGL). Keep ag's stdout for its own
        # output (demo lines, benchmark JSON) by sending the children's stdout to stderr.
        child.process = await asyncio.create_subprocess_exec(
            *child.args, env=child.env, stdout=sys.stderr.fileno()
        )
        child.exited = None
        self._watchers.append(asyncio.create_task(self._watch(child)))

    async def _watch(self, child: Child) -> None:
        assert child.process is not None
        code = await child.process.wait()
        child.exited = code
        child.ready = False
        if self.stopping:
            return
        log.error("%s/%s exited with status %d", child.service, child.instance, code)
        # Stateless workers come back by themselves; the twin, executor and control hold state a restart would
        # silently lose, so their death stays visible (the episode that used them fails with the reason).
        if child.service in RESTARTABLE and child.ready_once and child.restarts < MAX_RESTARTS:
            child.restarts += 1
            await asyncio.sleep(RESTART_DELAY_S)
            if not self.stopping:
                log.warning("restarting %s/%s (restart %d)", child.service, child.instance, child.restarts)
                await self._spawn(child)

    def _on_alive(self, service: str, instance: str, alive: bool) -> None:
        for child in self.children:
            if child.service == service and child.instance == instance:
                child.ready = alive
                child.ready_once = child.ready_once or alive

    async def wait_ready(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            dead = [c for c in self.children if c.exited is not None and not c.ready_once]
            if dead:
                names = ", ".join(f"{c.service}/{c.instance} (status {c.exited})" for c in dead)
                raise AGError(f"services exited while starting: {names}")
            if all(c.ready for c in self.children):
                return
            await asyncio.sleep(0.1)
        waiting = ", ".join(f"{c.service}/{c.instance}" for c in self.children if not c.ready)
        raise AGError(f"services did not announce themselves within {timeout:.0f} s: {waiting}")

    async def control_port(self) -> int:
        assert self.hub is not None
        endpoint = keys.health("control")
        reply = await self.hub.request(
            endpoint.key(self.config.cell, self.config.control.instance),
            endpoint,
            HealthRequest(),
            timeout=5.0,
        )
        return int(reply.detail["port"])  # type: ignore[arg-type]

    async def stop(self) -> None:
        self.stopping = True
        running = [c for c in self.children if c.process is not None and c.exited is None]
        for child in running:
            with contextlib.suppress(ProcessLookupError):
                child.process.send_signal(signal.SIGTERM)  # type: ignore[union-attr]
        deadline = time.monotonic() + GRACE_S
        for child in running:
            assert child.process is not None
            try:
                await asyncio.wait_for(child.process.wait(), max(0.1, deadline - time.monotonic()))
            except TimeoutError:
                log.warning(
                    "%s/%s did not stop within %.0f s: killing it", child.service, child.instance, GRACE_S
                )
                with contextlib.suppress(ProcessLookupError):
                    child.process.kill()
                await child.process.wait()
        for watcher in self._watchers:
            watcher.cancel()
        if self.hub is not None:
            await self.hub.close()
            self.hub = None


def _install_stop(stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)


async def _up(config: ProjectConfig, path: Path, overrides: list[str], ready_timeout: float) -> int:
    stop = asyncio.Event()
    _install_stop(stop)
    supervisor = Supervisor(config, path, overrides)
    try:
        await supervisor.start()
        waiter = asyncio.create_task(supervisor.wait_ready(ready_timeout))
        stopper = asyncio.create_task(stop.wait())
        await asyncio.wait({waiter, stopper}, return_when=asyncio.FIRST_COMPLETED)
        if waiter.done():
            waiter.result()
            port = await supervisor.control_port()
            print(
                f"AntiGrounding is up on cell {config.cell}: REST API http://{config.control.host}:{port} (Ctrl+C stops it)",
                flush=True,
            )
            await stop.wait()
        waiter.cancel()
        stopper.cancel()
        return 0
    except AGError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        await supervisor.stop()


def _step_line(step: dict[str, Any]) -> str:
    chosen = f"T{step['chosen']} S={step['chosen_score']:.2f}" if step.get("chosen") is not None else "none"
    seconds = step.get("timings_ms", {}).get("total_ms", 0.0) / 1000
    return (
        f"step {step['index']:>2} | stage {step['stage_name']} t'={step['stage_step']} | "
        f"feasible {step['feasible']}/{len(step['candidates'])} | chosen {chosen} | {seconds:5.2f} s | {step['outcome']}"
    )


async def _demo(
    config: ProjectConfig, path: Path, overrides: list[str], body: dict[str, Any], ready_timeout: float
) -> int:
    stop = asyncio.Event()
    _install_stop(stop)
    supervisor = Supervisor(config, path, overrides)
    try:
        await supervisor.start()
        await supervisor.wait_ready(ready_timeout)
        port = await supervisor.control_port()
        base = f"http://{config.control.host}:{port}"
        print(
            f"services up; starting {body['task']} (seed {body['seed']}, variant {body['variant']}) via {base}",
            flush=True,
        )
        async with httpx.AsyncClient(base_url=base, timeout=30.0) as client:
            response = await client.post("/episodes", json=body)
            if response.status_code != 201:
                print(
                    f"error: POST /episodes answered {response.status_code}: {response.text}", file=sys.stderr
                )
                return 1
            episode_id = response.json()["id"]
            printed = 0
            while True:
                record = (await client.get(f"/episodes/{episode_id}")).json()
                for step in record["steps"][printed:]:
                    print(_step_line(step), flush=True)
                printed = len(record["steps"])
                if record["status"] not in ("pending", "running"):
                    break
                if stop.is_set():
                    await client.post(f"/episodes/{episode_id}/abort")
                    print("interrupted: episode aborted", flush=True)
                    return 130
                await asyncio.sleep(0.2)
        print(
            f"episode {episode_id} {record['status']}: {record['reason']} (simulated world, oracle evaluator)",
            flush=True,
        )
        return 0 if record["status"] == "succeeded" else 1
    except AGError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        await supervisor.stop()


def _config_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="TOML config file (default: $AG_CONFIG, else configs/default.toml)")
    parser.add_argument("--port", type=int, help="REST API port (overrides [control] port)")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key (TOML value)"
    )
    parser.add_argument(
        "--ready-timeout", type=float, default=120.0, help="seconds to wait for every service"
    )


# Tools and benchmarks live beside the service they exercise; each module has ``main(argv, prog) -> int`` and parses
# its own flags. Only those whose module exists are offered.
TOOLS = {
    "check-tasks": "services.twin.check_tasks",
    "replay": "services.control.replay",
    "refine": "services.control.refine",
    "export": "services.control.export",
}
BENCHES = {
    "filter": "services.twin.bench",
    "render": "services.render.bench",
    "latency": "services.fusion.bench",
    "tasks": "services.control.bench",
}


def _available(table: dict[str, str]) -> dict[str, str]:
    return {name: module for name, module in table.items() if importlib.util.find_spec(module) is not None}


def _dispatch(module: str, prog: str, argv: list[str]) -> int:
    entry = importlib.import_module(module)
    return int(entry.main(argv, prog=prog))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    tools, benches = _available(TOOLS), _available(BENCHES)
    if argv and argv[0] in tools:
        return _dispatch(tools[argv[0]], f"ag {argv[0]}", argv[1:])
    if argv and argv[0] == "bench" and len(argv) > 1 and argv[1] in benches:
        return _dispatch(benches[argv[1]], f"ag bench {argv[1]}", argv[2:])
    parser = argparse.ArgumentParser(
        prog="ag", description="AntiGrounding: VLM-guided manipulation over Zenoh"
    )
    commands = parser.add_subparsers(dest="command", required=True)
    up = commands.add_parser("up", help="start every service on this machine until interrupted")
    _config_args(up)
    demo = commands.add_parser("demo", help="ag up plus one episode through the REST API; exit 0 on success")
    _config_args(demo)
    demo.add_argument("--task", default="sponge_stacking")
    demo.add_argument("--seed", type=int, default=DEMO_SEED, help=f"reset seed (default {DEMO_SEED})")
    demo.add_argument("--variant", default="full")
    demo.add_argument("--verbose", action="store_true", help="show the services' info logs")
    commands.add_parser("tasks", help="list the tasks with their instructions")
    for name in tools:
        commands.add_parser(name, help=f"see ag {name} --help", add_help=False)
    bench = commands.add_parser("bench", help="benchmarks: " + (", ".join(benches) or "none yet"))
    bench.add_argument("name", choices=sorted(benches) or ["none"])
    args = parser.parse_args(argv)

    if args.command == "tasks":
        for name in tasks.task_names():
            task = tasks.load_task(name)
            print(f"{name:<22} {task.instruction}")
        return 0

    overrides = list(args.set)
    if args.port is not None:
        overrides.append(f"control.port={args.port}")
    if args.command == "demo" and not args.verbose:
        overrides.append('log_level="warning"')
    try:
        config, path = load_project_config(args.config, overrides)
        if args.command == "demo":
            tasks.load_task(args.task)
    except AGError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    setup_logging("info" if args.command == "up" or args.verbose else "warning", prefix="ag")
    path = path.resolve()
    if args.command == "up":
        return asyncio.run(_up(config, path, overrides, args.ready_timeout))
    body = {"task": args.task, "seed": args.seed, "variant": args.variant}
    return asyncio.run(_demo(config, path, overrides, body, args.ready_timeout))


if __name__ == "__main__":
    raise SystemExit(main())
