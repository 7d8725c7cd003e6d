"""The handle a test (or ``ag bench rtde``) holds on a fake controller it started: a child process on a loopback
address of its own (``python -m services.cli.fake_ur --until-stdin-closes``), driven through the control port."""

from __future__ import annotations

import contextlib
import json
import os
import random
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from services.cli.fake_ur.protocol import CONTROL_PORT, DASHBOARD_PORT


class FakeUR:
    """A fake controller in a child process, on a loopback address of its own; ``close()`` (or ``with``) ends it."""

    def __init__(self, process: subprocess.Popen[str], host: str) -> None:
        self.process = process
        self.host = host
        self._control = socket.create_connection((host, CONTROL_PORT), timeout=10)
        self._reader = self._control.makefile("r")

    @classmethod
    def start(cls, joints: list[float] | None = None, unlock_delay_s: float = 5.0, **kwargs: Any) -> FakeUR:
        for _ in range(20):
            host = f"127.{random.randint(1, 254)}.{random.randint(1, 254)}.{random.randint(2, 254)}"
            command = [
                sys.executable,
                "-m",
                "services.cli.fake_ur",
                "--until-stdin-closes",
                "--host",
                host,
                f"--unlock-delay={unlock_delay_s}",
            ]
            if joints is not None:
                command.append("--joints=" + ",".join(repr(float(v)) for v in joints))
            for key, value in kwargs.items():
                command.append(f"--{key.replace('_', '-')}={value}")
            process = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            assert process.stdout is not None
            line = process.stdout.readline()
            if line.startswith("ready"):
                return cls(process, host)
            process.wait(timeout=10)
        raise RuntimeError("no free loopback address for the fake UR controller")

    def raise_priority(self, priority: int) -> str:
        """Every thread of the fake's process to SCHED_FIFO ``priority``: it stands for a controller that is a computer
        of its own, which other work on this machine must not slow. Returns the scheduling it got ("normal" without
        the right to raise it)."""
        try:
            for task in Path(f"/proc/{self.process.pid}/task").iterdir():
                os.sched_setscheduler(int(task.name), os.SCHED_FIFO, os.sched_param(priority))
        except (PermissionError, FileNotFoundError, OSError):
            return "normal"
        return f"SCHED_FIFO {priority}"

    def call(self, op: str, **args: Any) -> dict[str, Any]:
        self._control.sendall((json.dumps({"op": op, **args}) + "\n").encode())
        reply = json.loads(self._reader.readline())
        if "error" in reply:
            raise RuntimeError(f"fake UR {op}: {reply['error']}")
        return reply

    def state(self) -> dict[str, Any]:
        return self.call("state")

    def records(self, kind: str | None = None) -> list[dict[str, Any]]:
        records = self.call("records")["records"]
        return [r for r in records if kind is None or r["kind"] == kind]

    def wait_for(self, predicate: Callable[[dict[str, Any]], bool], timeout: float = 10.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            state = self.state()
            if predicate(state) or time.monotonic() > deadline:
                return state
            time.sleep(0.02)

    def dashboard(self, command: str) -> str:
        """Send one dashboard command the way a person at a terminal would (``nc <robot> 29999``)."""
        with socket.create_connection((self.host, DASHBOARD_PORT), timeout=5) as sock:
            reader = sock.makefile("r")
            reader.readline()  # the welcome line
            sock.sendall((command + "\n").encode())
            return reader.readline().strip()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._control.close()
        if self.process.stdin is not None:
            with contextlib.suppress(OSError):
                self.process.stdin.close()
        try:
            self.process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        if self.process.stdout is not None:
            self.process.stdout.close()

    def __enter__(self) -> FakeUR:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextlib.contextmanager
def running(**kwargs: Any) -> Iterator[FakeUR]:
    fake = FakeUR.start(**kwargs)
    try:
        yield fake
    finally:
        fake.close()
