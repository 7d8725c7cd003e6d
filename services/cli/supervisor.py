"""The supervisor of one cell's services: each a child process, watched, restarted when stateless, stopped cleanly.

``ag up`` is the one-machine equivalent of ``docker compose up``: the supervisor plays the Zenoh router's part (it
listens on the endpoints the services dial, ``[zenoh] connect``), starts twin, executor, fusion, control, one
evaluator worker per configured evaluator, one perception service per ``[[perception]]`` source and the render
workers, waits until every one has announced itself by its
liveliness token, and on stop sends SIGTERM, then SIGKILL after a grace period. Children also stop by themselves if
their parent dies (``shared.service.PARENT_ENV``). The benchmarks start cells of their own with it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from services.cli.forkserver import SERVICES, ForkedProcess, ForkServer
from shared import keys
from shared.bus import Bus
from shared.config import ZenohSettings
from shared.errors import AGError, ConfigError, StateError
from shared.messages import HealthRequest
from shared.service import PARENT_ENV
from shared.settings.project import ProjectConfig
from shared.tokens import new_secret

log = logging.getLogger("ag")
GRACE_S = 10.0
RESTARTABLE = ("render", "evaluator", "fusion", "perception")
SECRET_HOLDERS = ("twin", "executor")  # the only services given the token secret
MAX_RESTARTS = 5
RESTART_DELAY_S = 0.5
_LOCAL = ("tcp/127.0.0.1:", "tcp/localhost:", "tcp/[::1]:", "unixsock-stream/")


@dataclass
class Child:
    service: str
    instance: str
    args: list[str]
    env: dict[str, str]
    process: asyncio.subprocess.Process | ForkedProcess | None = None
    exited: int | None = None
    ready: bool = False
    ready_once: bool = False  # announced itself at least once (a child failing at start is not restarted)
    restarts: int = field(default=0)


def process_cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` from ``/proc/<pid>/stat``, or None (no such file)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()  # after the command name, which may hold spaces
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Supervisor:
    """Starts, watches and stops the services of one cell as child processes."""

    def __init__(
        self,
        config: ProjectConfig,
        config_path: Path,
        overrides: list[str],
        services: tuple[str, ...] = SERVICES,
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
        # Services forked from one process that imported them (forkserver.py).
        self.forks: ForkServer | None = None
        self.stopping = False
        self.secret = os.environ.get(config.security.token_secret_env) or new_secret()

    def plan(self) -> list[Child]:
        c = self.config
        workers = c.render.workers or os.cpu_count() or 1
        layout = [
            ("twin", c.twin.instance),
            ("executor", c.executor.instance),
            *[("perception", p.name) for p in c.perception],
            *[("render", f"w{k}") for k in range(workers)],
            *[("evaluator", e.name) for e in c.evaluators],
            ("fusion", c.fusion.instance),
            ("control", c.control.instance),
        ]
        base_env = self._environment()
        base_env[PARENT_ENV] = str(os.getpid())
        children = []
        for service, instance in layout:
            if service not in self.services:
                continue
            env = dict(base_env)
            if service in SECRET_HOLDERS:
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

    def _environment(self) -> dict[str, str]:
        """This process's environment without the token secret: what every child and the fork server start from."""
        return {k: v for k, v in os.environ.items() if k != self.config.security.token_secret_env}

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
        if any(child.service not in SECRET_HOLDERS for child in self.children):
            self.forks = await ForkServer.start(self._environment())
        for child in self.children:
            await self._spawn(child)

    async def _spawn(self, child: Child) -> None:
        # Services never write results to stdout; native libraries do (pybullet, EGL). Keep ag's stdout for its own
        # output (demo lines, benchmark JSON) by sending the children's stdout to stderr.
        process: asyncio.subprocess.Process | ForkedProcess
        # The token secret never passes through the fork server (its memory is every later child's): its holders,
        # the twin and the executor, start as interpreters of their own.
        if self.forks is not None and child.service not in SECRET_HOLDERS:
            process = await self.forks.spawn(child.args[2], child.args[3:], child.env)
        else:
            process = await asyncio.create_subprocess_exec(
                *child.args, env=child.env, stdout=sys.stderr.fileno()
            )
        child.process, child.exited = process, None
        self._watchers.append(asyncio.create_task(self._watch(child, process)))

    async def _watch(self, child: Child, process: asyncio.subprocess.Process) -> None:
        code = await process.wait()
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

    def require_hub(self) -> Bus:
        """The supervisor's own Zenoh session (the hub the services meet on), once started."""
        if self.hub is None:
            raise StateError("the supervisor is not started (or stopped): it has no Zenoh session")
        return self.hub

    async def control_port(self) -> int:
        endpoint = keys.health("control")
        reply = await self.require_hub().request(
            endpoint.key(self.config.cell, self.config.control.instance),
            endpoint,
            HealthRequest(),
            timeout=5.0,
        )
        return int(reply.detail["port"])  # type: ignore[arg-type]

    def cpu_seconds(self) -> dict[str, float]:
        """CPU time (user + system, seconds) each service's running processes have used, by service; empty where
        the system does not say (``/proc`` is Linux's). What a study's time goes to, process by process."""
        used: dict[str, float] = {}
        for child in self.children:
            if child.process is None or child.exited is not None:
                continue
            seconds = process_cpu_seconds(child.process.pid)
            if seconds is not None:
                used[child.service] = used.get(child.service, 0.0) + seconds
        return used

    async def stop(self) -> None:
        self.stopping = True
        running = [(c, c.process) for c in self.children if c.process is not None and c.exited is None]
        for _, process in running:
            with contextlib.suppress(ProcessLookupError):  # it exited between the check and the signal
                process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + GRACE_S
        for child, process in running:
            try:
                await asyncio.wait_for(process.wait(), max(0.1, deadline - time.monotonic()))
            except TimeoutError:
                log.warning(
                    "%s/%s did not stop within %.0f s: killing it", child.service, child.instance, GRACE_S
                )
                with contextlib.suppress(ProcessLookupError):
                    process.kill()
                await process.wait()
        for watcher in self._watchers:
            watcher.cancel()
        if self.forks is not None:
            await self.forks.close()
            self.forks = None
        if self.hub is not None:
            await self.hub.close()
            self.hub = None
