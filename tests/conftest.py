"""Shared fixtures: a real Zenoh hub per test (a unix socket in the test's tmp dir), the project config pointed at
it, and a helper that starts real services in the test process and shuts every one down (sessions closed).

Tests wait on readiness, never on a fixed sleep: ``eventually`` polls a probe until it holds (with a deadline),
``answered`` retries a request until its queryable is routed, ``service_ready`` waits for a service's liveliness
token and a health answer. A sleep left in a test waits out something deliberate (a lease, an injected delay) or
bounds a negative check ("nothing arrives"); it says so in a comment.
"""

from __future__ import annotations

import asyncio
import inspect
import os
import sys
import time
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from services.cli.reference import ReferenceSolver
from services.cli.supervisor import Supervisor
from services.control.episode import EpisodeRunner
from services.control.records import EpisodeRecord
from services.control.store import EpisodeStore
from services.twin.twin import DigitalTwin
from shared import keys, tasks
from shared.bus import Bus, free_tcp_port
from shared.codec import Message
from shared.config import PROJECT_ROOT, ZenohSettings
from shared.errors import NoResponder, RequestTimeout
from shared.keys import Endpoint
from shared.messages import HealthReply, HealthRequest
from shared.service import Service
from shared.settings.project import ProjectConfig, load_project_config
from shared.settings.twin import TwinConfig

# pytest rewrites every test module's asserts when it imports it, and caches the result beside the module only where
# bytecode may be written. Where PYTHONDONTWRITEBYTECODE is set (this project's CI machine sets it) every worker
# redid it on every run: collection took 8.1 s of CPU per worker instead of 4.0 s. The suite writes its caches
# (git ignores __pycache__/); the processes it starts still honour the variable.
sys.dont_write_bytecode = False

SECRET = "test-secret-0123456789abcdef"


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto`` (pyproject addopts): one worker more than the cores, at most 8. The tests mostly wait (on Zenoh
    sockets, deadlines, the fake robot's 125 Hz clock, child processes), so a worker beyond the cores keeps them busy;
    every test already takes its own free port, unix socket and temporary folder, so workers share nothing."""
    return min(8, (os.cpu_count() or 1) + 1)


def free_port() -> int:
    return free_tcp_port()


# ------------------------------------------------------------------------------------------ readiness
# What a request gets while its queryable is not routed to the caller's session yet.
NOT_ROUTED: tuple[type[BaseException], ...] = (NoResponder, RequestTimeout)


async def eventually(
    probe: Callable[[], Any],
    what: str,
    *,
    timeout: float = 10.0,
    interval: float = 0.05,
    retry: Sequence[type[BaseException]] = (),
    until: Callable[[Any], bool] = bool,
) -> Any:
    """Call ``probe()`` (awaited if it returns an awaitable) until ``until(result)`` holds (by default: the result
    is truthy), and return that result; ``retry``: exceptions that mean "not yet" (any other propagates). Past
    ``timeout`` s: ``AssertionError`` naming ``what`` and the last outcome."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    retried = tuple(retry)
    while True:
        try:
            last: Any = probe()
            if inspect.isawaitable(last):
                last = await last
        except retried as exc:
            last = exc
        else:
            if until(last):
                return last
        if loop.time() >= deadline:
            raise AssertionError(f"{what}: not within {timeout:.1f} s (last: {last!r})")
        await asyncio.sleep(interval)


async def answered(
    bus: Bus,
    key: str,
    endpoint: Endpoint[Any, Any],
    message: Message,
    *,
    timeout: float = 10.0,
    request_timeout: float = 2.0,
) -> Any:
    """``bus.request``, sent again while the key is not routed to ``bus``'s session yet (``NOT_ROUTED``); the
    first answer is returned, an error answer (``RemoteError``) is raised. Only for requests safe to repeat."""
    return await eventually(
        lambda: bus.request(key, endpoint, message, timeout=request_timeout),
        f"an answer on {key}",
        timeout=timeout,
        retry=NOT_ROUTED,
    )


async def service_ready(
    bus: Bus, service: str, instance: str, *, token: bool = True, timeout: float = 20.0
) -> HealthReply:
    """Wait until ``bus``'s session sees ``service/instance``'s liveliness token (unless ``token=False``) and gets a
    ``running`` health answer from it. The health queryable is declared after the service's own (``launch``), so
    its answer proves those are routed too; and since a session's messages reach a peer in order, it also proves
    that the peer holds every subscriber ``bus`` declared before asking."""
    if token:
        await eventually(
            lambda: _has_token(bus, service, instance),
            f"the liveliness token of {service}/{instance}",
            timeout=timeout,
        )
    endpoint = keys.health(service)
    reply: HealthReply = await answered(
        bus, endpoint.key(bus.cell, instance), endpoint, HealthRequest(), timeout=timeout
    )
    assert reply.state == "running", reply
    return reply


async def health(bus: Bus, service: str, instance: str = "main", timeout: float = 10.0) -> HealthReply:
    """One health request (``eventually(lambda: health(bus, "fusion"), ..., until=...)`` polls a detail)."""
    endpoint = keys.health(service)
    return await bus.request(endpoint.key(bus.cell, instance), endpoint, HealthRequest(), timeout)


async def _has_token(bus: Bus, service: str, instance: str) -> bool:
    return (service, instance) in await bus.alive(service, timeout=0.5)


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
    hub: Bus, config: ProjectConfig, peer: Callable[[], ZenohSettings], client_bus: Bus
) -> AsyncIterator[StartFn]:
    """``await start_service(TwinService, "main")``: a real service on its own Zenoh session, stopped after the test.

    It returns once the service is ready: ``client_bus`` sees its token and gets its health answer, and it and every
    service started before it answer each other's health (peers reach each other over direct links, made one by
    one: a render worker must reach the twin it mirrors, fusion the workers it asks)."""
    started: list[tuple[Service, Bus]] = []

    async def start(service_type: type[Service], instance: str, project: ProjectConfig | None = None) -> Any:
        cfg = project or config
        bus = await Bus.connect(peer(), cfg.cell)
        service = service_type(bus, instance, cfg)
        await service.launch()
        started.append((service, bus))
        await service_ready(client_bus, service.name, instance)
        for other, other_bus in started[:-1]:
            await service_ready(bus, other.name, other.instance, token=False)
            await service_ready(other_bus, service.name, instance, token=False)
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
    tmp_path: Path, *extra: str, config_file: str = "default.toml"
) -> AsyncIterator[tuple[Supervisor, httpx.AsyncClient, list[str]]]:
    """Every service as its own process under ``ag up``'s supervisor, and an HTTP client on its REST API.
    ``config_file``: the file of ``configs/`` the system runs (``paper.toml``: the paper preset)."""
    overrides = system_overrides(tmp_path, *extra)
    config, path = load_project_config(PROJECT_ROOT / "configs" / config_file, overrides)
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


async def whole_episode(client: httpx.AsyncClient, episode: str) -> dict:
    """The episode's overview with ``steps`` replaced by every step's whole record (one request per step, as the
    API serves them: ``GET /episodes/{id}`` is a summary)."""
    record = (await client.get(f"/episodes/{episode}")).json()
    summaries = (await client.get(f"/episodes/{episode}/steps", params={"limit": 1000})).json()
    assert len(summaries) == record["steps"], (len(summaries), record["steps"])
    steps = [(await client.get(f"/episodes/{episode}/steps/{s['index']}")).json() for s in summaries]
    return {**record, "steps": steps}


async def run_episode(client: httpx.AsyncClient, body: dict, timeout: float = 150) -> dict:
    """Start an episode, wait for its end, and return it whole (``whole_episode``)."""
    response = await client.post("/episodes", json=body)
    assert response.status_code == 201, response.text
    episode = response.json()["id"]
    await episode_until(client, episode, ended, timeout)
    return await whole_episode(client, episode)


async def episode_in_process(
    bus: Bus, project: ProjectConfig, store: EpisodeStore, variant: str = "full", seed: int = 0
) -> EpisodeRecord:
    """One sponge_stacking episode with the oracle on the simulated world, run to its end by control's own loop
    (``EpisodeRunner``) in the test's process against the services the test started; the record it returns."""
    task = tasks.load_task("sponge_stacking")
    record = EpisodeRecord(
        id=uuid.uuid4().hex[:12],
        task=task.name,
        instruction=task.instruction,
        seed=seed,
        variant=variant,
        evaluators=["oracle"],
        backend="sim",
        status="pending",
        created_at=time.time(),
    )
    store.save_episode(record)
    return await EpisodeRunner(bus, project, store, record, store.save_event).run()


def twin_after(task: str, seed: int, stages: int) -> DigitalTwin:
    """A twin reset to ``task`` whose first ``stages`` stages its reference solution has done (real twin, public
    operations only). The caller closes it."""
    twin = DigitalTwin(TwinConfig(), "c0", SECRET.encode())
    twin.reset("ep", task, seed)
    solver = ReferenceSolver(twin)
    for index, stage in enumerate(twin.task.stages[:stages]):
        getattr(solver, f"_{stage.kind}")(index, stage)
    return twin


@pytest.fixture(scope="module")
def sponge() -> Any:
    """The sponge-stacking scene as reset, in a render mirror: (mirror, scene, state)."""
    from services.render.renderer import SceneMirror
    from shared.sim.world import World

    scene = tasks.load_task("sponge_stacking").reset(0)
    mirror = SceneMirror("tiny")
    mirror.load(scene)
    source = World(scene, gravity=False)
    try:
        state = source.snapshot("e", 1)
    finally:
        source.close()
    mirror.apply(state)
    yield mirror, scene, state
    mirror.close()
