"""The fork server ``ag up`` starts its services from: a forked service runs as ``python -m`` would, its end and
status are reported, signals reach it, and it stops by itself when the server (and so the supervisor) is gone."""

from __future__ import annotations

import asyncio
import os
import signal
import time

import pytest

from services.cli.forkserver import ForkServer
from shared.bus import Bus, free_tcp_port
from shared.config import ZenohSettings
from shared.service import PARENT_ENV


def _fusion_argv(port: int) -> list[str]:
    """A real fusion service on a Zenoh peer of its own (it needs nobody else to start and announce itself)."""
    return [
        "--instance", "main",
        "--set", "zenoh.connect=[]",
        "--set", f'zenoh.listen=["tcp/127.0.0.1:{port}"]',
        "--set", 'log_level="warning"',
    ]  # fmt: skip


async def _announced(port: int, service: str, deadline_s: float = 30.0) -> Bus:
    """A peer of the service's; returns once the service's liveliness token is seen."""
    bus = await Bus.connect(
        ZenohSettings(mode="peer", connect=[f"tcp/127.0.0.1:{port}"], listen=[], multicast_scouting=False),
        "c0",
    )
    seen = asyncio.Event()
    loop = asyncio.get_running_loop()
    bus.watch_alive(service, lambda s, i, alive: alive and loop.call_soon_threadsafe(seen.set))
    await asyncio.wait_for(seen.wait(), deadline_s)
    return bus


@pytest.fixture
async def server():
    started = await ForkServer.start(dict(os.environ))
    assert started is not None, "the fork server should start here (one thread after its imports)"
    yield started
    await started.close()


async def test_a_forked_service_exits_with_the_status_python_m_would_give(server):
    shown = await server.spawn("services.fusion", ["--help"], dict(os.environ))
    refused = await server.spawn("services.fusion", ["--set", "no_such_key=1"], dict(os.environ))
    assert await asyncio.wait_for(shown.wait(), 30) == 0  # argparse's help
    assert await asyncio.wait_for(refused.wait(), 30) == 2  # the config error's status
    with pytest.raises(ProcessLookupError):
        shown.send_signal(signal.SIGTERM)  # an ended child is never signalled (its pid may be another's now)


async def test_a_forked_service_runs_stops_on_sigterm_and_reports_it(server):
    port = free_tcp_port()
    process = await server.spawn("services.fusion", _fusion_argv(port), dict(os.environ))
    bus = await _announced(port, "fusion")
    try:
        process.send_signal(signal.SIGTERM)
        assert await asyncio.wait_for(process.wait(), 30) == 0  # a clean stop, as an exec'd service's
    finally:
        await bus.close()


async def test_forked_services_stop_by_themselves_when_the_server_is_gone():
    """The server lives as long as its supervisor (it exits when its stdin closes); a child whose parent is gone
    stops within its half-second watch, even with the server SIGKILLed and nobody left to report it."""
    server = await ForkServer.start(dict(os.environ))
    assert server is not None
    port = free_tcp_port()
    process = await server.spawn("services.fusion", _fusion_argv(port), {**os.environ, PARENT_ENV: "1"})
    bus = await _announced(port, "fusion")
    try:
        os.kill(server._process.pid, signal.SIGKILL)
        started = time.monotonic()
        code = await asyncio.wait_for(process.wait(), 30)
        assert time.monotonic() - started < 10
        assert code == -signal.SIGKILL  # unknown: the server that would have reaped it is gone
    finally:
        await bus.close()
        await server.close()


async def test_exec_is_one_setting_away(monkeypatch):
    monkeypatch.setenv("AG_SPAWN", "exec")
    assert await ForkServer.start(dict(os.environ)) is None
