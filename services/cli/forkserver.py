"""A fork server for ``ag up``'s services: one process imports the services' code once, then forks each service.

Why: a service process spends 0.75-1.3 s of CPU importing numpy, Zenoh, PyBullet, OpenCV, pydantic and the
project before it does anything, and ``ag up`` starts nine of them (two render workers, an evaluator per model):
about 8 s of CPU per cell on these two cores, which is most of a cell's start and most of the slow test tier. The
server imports every service's modules once (~1.1 s) and forks a child per service, which then runs
``python -m services.<name>`` as an exec'd one would (``runpy``), with its own argv and environment.

The protocol is JSON lines on the server's stdin and stdout, never pickle:

- server -> supervisor, once: ``{"ready": true, "threads": n}`` after the imports. Forking a process that has other
  threads is unsafe (a child gets only the forking thread, and locks the others held stay held), so the server
  sets ``OPENBLAS_NUM_THREADS=1`` before numpy loads (numpy's and OpenCV's OpenBLAS would each start a thread pool)
  and says how many threads it has; the supervisor forks only from a server with one, and execs otherwise.
- supervisor -> server: ``{"op": "fork", "module": ..., "argv": [...], "env": {...}}``, answered with
  ``{"pid": n}`` in order; ``{"op": "signal", "pid": n, "signal": s}``.
- server -> supervisor: ``{"exit": pid, "code": c}`` when a child ends (its exit status, or minus the signal that
  ended it, as ``asyncio.subprocess.Process.returncode``).

The server reaps its children itself and signals only children it has not reaped, so a signal never reaches a
process that reused an ended child's pid. It ignores SIGINT (a Ctrl-C in a terminal reaches the whole process
group: the children stop and the server reports them), and it exits when its stdin closes: when the supervisor
stops, or dies, after which each child sees its parent gone (``shared.service.PARENT_ENV``) and stops itself.

Consequences a user may notice: services started by ``ag up`` run OpenBLAS single-threaded (their arrays are
small; with ``OPENBLAS_NUM_THREADS`` set above 1 the server has threads and ``ag up`` execs each service as before),
and share the server's string hash seed. ``AG_SPAWN=exec`` starts every service as its own interpreter.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import json
import logging
import os
import select
import signal
import sys
from pathlib import Path
from typing import Any

import setproctitle

from shared.service import PARENT_ENV

log = logging.getLogger("ag")

SERVICES = ("twin", "executor", "perception", "render", "evaluator", "fusion", "control")
SPAWN_ENV = "AG_SPAWN"  # "exec": no fork server


# ----------------------------------------------------------------------------------------------- the server
def _threads() -> int:
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return 1


def _send(message: dict[str, Any]) -> None:
    os.write(1, (json.dumps(message) + "\n").encode())


def _child(request: dict[str, Any]) -> None:
    """In the forked child: become ``python -m <module> <argv>``; exits the interpreter, never returns."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    # Services never write results to stdout; native libraries do (pybullet): the supervisor's stderr, as exec'd.
    os.dup2(2, 1)
    env = dict(request["env"])
    if PARENT_ENV in env:
        env[PARENT_ENV] = str(os.getppid())  # the server: it lives exactly as long as the supervisor
    # What ps and top show: the service's own command line, not the server's (before the environment changes:
    # the title takes the space of the server's argv and environment strings).
    setproctitle.setproctitle(" ".join([sys.executable, "-m", request["module"], *request["argv"]]))
    os.environ.clear()
    os.environ.update(env)
    sys.argv = ["-m", *request["argv"]]
    import runpy

    runpy.run_module(request["module"], run_name="__main__", alter_sys=True)
    raise SystemExit(0)


def serve() -> None:
    """The server's loop: fork on request, reap, report; until stdin closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    setproctitle.setproctitle(
        setproctitle.getproctitle()
    )  # claims the title's space while the environment is ours
    for name in SERVICES:
        importlib.import_module(f"services.{name}.service")
    importlib.import_module("services.runner")
    _send({"ready": True, "threads": _threads()})
    live: set[int] = set()
    pending = b""
    while True:
        readable, _, _ = select.select([0], [], [], 0.05)
        while live:  # reap every child that ended, in any order
            pid, status = os.waitpid(-1, os.WNOHANG)
            if pid == 0:
                break
            live.discard(pid)
            _send({"exit": pid, "code": os.waitstatus_to_exitcode(status)})
        if not readable:
            continue
        chunk = os.read(0, 65536)
        if not chunk:
            return  # the supervisor closed our stdin, or died: the children follow (their parent is gone)
        pending += chunk
        *lines, pending = pending.split(b"\n")
        for line in lines:
            if not line.strip():
                continue
            request = json.loads(line)
            if request["op"] == "signal":
                if request["pid"] in live:
                    os.kill(request["pid"], request["signal"])
                continue
            pid = os.fork()
            if pid == 0:
                _child(request)
            live.add(pid)
            _send({"pid": pid})


# ----------------------------------------------------------------------------------------------- the client
class ForkedProcess:
    """A service forked by the server, with the part of ``asyncio.subprocess.Process`` the supervisor uses."""

    def __init__(self, server: ForkServer, pid: int) -> None:
        self._server = server
        self.pid = pid
        self.returncode: int | None = None
        self._ended = asyncio.Event()

    def _exited(self, code: int) -> None:
        self.returncode = code
        self._ended.set()

    async def wait(self) -> int:
        await self._ended.wait()
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.returncode is not None:
            raise ProcessLookupError(f"process {self.pid} has ended")
        self._server.signal(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class ForkServer:
    """The supervisor's side: starts the server, forks services through it, learns how they end."""

    def __init__(self, process: asyncio.subprocess.Process) -> None:
        self._process = process
        self._forks: asyncio.Queue[asyncio.Future[int]] = asyncio.Queue()
        self._children: dict[int, ForkedProcess] = {}
        self._reader: asyncio.Task[None] | None = None

    @classmethod
    async def start(cls, env: dict[str, str]) -> ForkServer | None:
        """A ready server, or None (with the reason logged) where services must be exec'd instead."""
        if os.environ.get(SPAWN_ENV) == "exec" or not hasattr(os, "fork"):
            return None
        env = {**env, "OPENBLAS_NUM_THREADS": env.get("OPENBLAS_NUM_THREADS", "1")}
        process = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "services.cli.forkserver", env=env,
            stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE,
        )  # fmt: skip
        assert process.stdout is not None
        try:
            line = await asyncio.wait_for(process.stdout.readline(), 120)
            hello = json.loads(line) if line else {}
        except (TimeoutError, ValueError):
            hello = {}
        server = cls(process)
        if not hello.get("ready"):
            log.warning("the fork server did not start: starting every service as its own interpreter")
            await server.close()
            return None
        if hello.get("threads") != 1:
            log.warning(
                "the fork server has %s threads after its imports (OPENBLAS_NUM_THREADS above 1?): forking it is "
                "unsafe, so every service starts as its own interpreter",
                hello.get("threads"),
            )
            await server.close()
            return None
        server._reader = asyncio.create_task(server._read())
        return server

    def _write(self, message: dict[str, Any]) -> None:
        stdin = self._process.stdin
        if stdin is None or stdin.is_closing():
            raise ProcessLookupError("the fork server has stopped")
        stdin.write((json.dumps(message) + "\n").encode())

    async def spawn(self, module: str, argv: list[str], env: dict[str, str]) -> ForkedProcess:
        forked: asyncio.Future[int] = asyncio.get_running_loop().create_future()
        await self._forks.put(forked)
        self._write({"op": "fork", "module": module, "argv": argv, "env": env})
        pid = await forked
        return self._children[pid]

    def signal(self, pid: int, sig: int) -> None:
        self._write({"op": "signal", "pid": pid, "signal": int(sig)})

    async def _read(self) -> None:
        assert self._process.stdout is not None
        while line := await self._process.stdout.readline():
            message = json.loads(line)
            if "pid" in message:
                self._children[message["pid"]] = ForkedProcess(self, message["pid"])
                self._forks.get_nowait().set_result(message["pid"])
            elif "exit" in message:
                child = self._children.pop(message["exit"], None)
                if child is not None:
                    child._exited(message["code"])
        # The server is gone: its children stop by themselves (their parent is gone), and nobody reports them now.
        for pid, child in list(self._children.items()):
            # No event tells a process's end to one that is not its parent: poll.
            while _alive(pid):  # noqa: ASYNC110
                await asyncio.sleep(0.1)
            child._exited(-signal.SIGKILL)
        self._children.clear()

    async def close(self) -> None:
        if self._process.stdin is not None and not self._process.stdin.is_closing():
            self._process.stdin.close()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._process.wait(), 10)
        if self._process.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                self._process.kill()
            await self._process.wait()
        if self._reader is not None:
            await self._reader


def _alive(pid: int) -> bool:
    """Whether ``pid`` still runs (a zombie waiting for its new parent to reap it does not)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


if __name__ == "__main__":
    serve()
