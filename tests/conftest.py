"""Shared fixtures: a real Zenoh hub per test (a unix socket in the test's tmp dir), the project config pointed at
it, and a helper that starts real services in the test process and shuts every one down (sessions closed)."""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from services.cli import Supervisor
from services.config import ProjectConfig, load_project_config
from services.twin.config import TwinConfig
from services.twin.reference import ReferenceSolver
from services.twin.twin import DigitalTwin
from shared.bus import Bus, free_tcp_port
from shared.config import PROJECT_ROOT, ZenohSettings
from shared.service import Service

SECRET = "test-secret-0123456789abcdef"


def free_port() -> int:
    return free_tcp_port()


@pytest.fixture
def endpoint(tmp_path: Path) -> str:
    # Unix socket paths are limited to ~107 bytes; pytest's tmp dirs are well below that.
    path = tmp_path / "z.sock"
    assert len(str(path)) < 100, path
    return f"unixsock-stream/{path}"


@pytest.fixture
def listen(tmp_path: Path) -> Callable[[], list[str]]:
    """A fresh unix-socket listen endpoint per session: Zenoh peers only reach each other when each one listens
    (measured: peers that only dial a common hub peer or router see none of each other's queryables)."""
    count = iter(range(10_000))
    return lambda: [f"unixsock-stream/{tmp_path}/p{next(count)}.sock"]


@pytest.fixture
def peer(endpoint: str, listen: Callable[[], list[str]]) -> Callable[[], ZenohSettings]:
    return lambda: ZenohSettings(mode="peer", connect=[endpoint], listen=listen(), multicast_scouting=False)


@pytest.fixture
async def hub(endpoint: str) -> AsyncIterator[Bus]:
    """The peer the services of a test meet at (what `ag up` or the compose router is in production)."""
    bus = await Bus.connect(ZenohSettings(mode="peer", connect=[], listen=[endpoint]), "c0")
    try:
        yield bus
    finally:
        await bus.close()


@pytest.fixture
def secret(monkeypatch: pytest.MonkeyPatch) -> str:
    monkeypatch.setenv("AG_TOKEN_SECRET", SECRET)
    return SECRET


def make_config(tmp_path: Path, endpoint: str, *extra: str) -> ProjectConfig:
    overrides = [
        f'zenoh.connect=["{endpoint}"]',
        "zenoh.listen=[]",
        f'control.store="{tmp_path}/episodes.sqlite"',
        "control.port=0",
        "render.width=320",
        "render.height=240",
        *extra,
    ]
    config, _ = load_project_config(PROJECT_ROOT / "configs" / "default.toml", overrides)
    return config


@pytest.fixture
def config(tmp_path: Path, endpoint: str, secret: str) -> ProjectConfig:
    return make_config(tmp_path, endpoint)


StartFn = Callable[..., Awaitable[Any]]


@pytest.fixture
async def start_service(
    hub: Bus, config: ProjectConfig, peer: Callable[[], ZenohSettings]
) -> AsyncIterator[StartFn]:
    """``await start_service(TwinService, "main")``: a real service on its own Zenoh session, stopped after the test."""
    started: list[tuple[Service, Bus]] = []

    async def start(service_type: type[Service], instance: str, project: ProjectConfig | None = None) -> Any:
        cfg = project or config
        bus = await Bus.connect(peer(), cfg.cell)
        service = service_type(bus, instance, cfg)
        await service.launch()
        started.append((service, bus))
        return service

    try:
        yield start
    finally:
        for service, bus in reversed(started):
            await service.shutdown()
            await bus.close()


@pytest.fixture
async def client_bus(
    hub: Bus, config: ProjectConfig, peer: Callable[[], ZenohSettings]
) -> AsyncIterator[Bus]:
    """A session playing the caller (control, fusion) in per-service tests."""
    bus = await Bus.connect(peer(), config.cell)
    try:
        yield bus
    finally:
        await bus.close()


def subprocess_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env.update(extra)
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def system_overrides(tmp_path: Path, *extra: str) -> list[str]:
    """Config overrides for a whole system under test: its own hub port, REST port and store, small renders."""
    return [
        f'zenoh.connect=["tcp/127.0.0.1:{free_port()}"]',
        f"control.port={free_port()}",
        f'control.store="{tmp_path}/episodes.sqlite"',
        "render.workers=2",
        "render.width=320",
        "render.height=240",
        'log_level="warning"',
        *extra,
    ]


@asynccontextmanager
async def running_system(
    tmp_path: Path, *extra: str
) -> AsyncIterator[tuple[Supervisor, httpx.AsyncClient, list[str]]]:
    """Every service as its own process under ``ag up``'s supervisor, and an HTTP client on its REST API."""
    overrides = system_overrides(tmp_path, *extra)
    config, path = load_project_config(PROJECT_ROOT / "configs" / "default.toml", overrides)
    supervisor = Supervisor(config, path, overrides)
    await supervisor.start()
    try:
        await supervisor.wait_ready(120)
        port = await supervisor.control_port()
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
            yield supervisor, client, overrides
    finally:
        await supervisor.stop()


async def episode_until(
    client: httpx.AsyncClient, episode: str, predicate: Callable[[dict], bool], timeout: float = 150
) -> dict:
    deadline = time.monotonic() + timeout
    record: dict = {}
    while time.monotonic() < deadline:
        record = (await client.get(f"/episodes/{episode}")).json()
        if predicate(record):
            return record
        await asyncio.sleep(0.2)
    raise AssertionError(f"episode {episode}: condition not reached; last status {record.get('status')}")


def ended(record: dict) -> bool:
    return record["status"] not in ("pending", "running")


async def run_episode(client: httpx.AsyncClient, body: dict, timeout: float = 150) -> dict:
    response = await client.post("/episodes", json=body)
    assert response.status_code == 201, response.text
    return await episode_until(client, response.json()["id"], ended, timeout)


def twin_after(task: str, seed: int, stages: int) -> DigitalTwin:
    """A twin reset to ``task`` whose first ``stages`` stages its reference solution has done (real twin, public
    operations only). The caller closes it."""
    twin = DigitalTwin(TwinConfig(), "c0", SECRET.encode())
    twin.reset("ep", task, seed)
    solver = ReferenceSolver(twin)
    for index, stage in enumerate(twin.task.stages[:stages]):
        getattr(solver, f"_{stage.kind}")(index, stage)
    return twin
