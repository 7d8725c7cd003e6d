"""Service lifecycle shared by all six services: start, announce, serve health, run until a signal, stop.

A service subclasses ``Service`` and implements ``start`` (declare its queryables and subscribers on ``self.bus``)
and optionally ``stop``. ``run_service`` is what every ``services/<name>/__main__.py`` calls:

    raise SystemExit(run_service(TwinService, config.zenoh, config.cell, "main", config=config))

It opens the Zenoh session, starts the service, declares the liveliness token ``ag/<cell>/alive/<service>/<instance>``
and a ``health`` queryable answered from the asyncio loop (a token proves the session lives, the health answer proves
the loop does), waits for SIGINT/SIGTERM, then stops the service and closes every Zenoh entity in order.
"""

from __future__ import annotations

import asyncio
import enum
import logging
import os
import signal
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

from shared import keys
from shared.bus import Bus
from shared.config import ZenohSettings
from shared.errors import AGError
from shared.messages import HealthReply, HealthRequest

log = logging.getLogger("ag.service")
T = TypeVar("T")


class SerialWorker:
    """One thread that runs blocking work (a PyBullet client, a robot driver) in arrival order.

    PyBullet clients are not thread-safe: a service that owns one runs every call on this single thread, while its
    asyncio loop stays free to answer health queries.
    """

    def __init__(self, name: str) -> None:
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=name)

    async def run(self, fn: Callable[..., T], *args: Any) -> T:
        return await asyncio.get_running_loop().run_in_executor(self._pool, fn, *args)

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True)


class ServiceState(enum.Enum):
    NEW = "new"
    STARTING = "starting"
    RUNNING = "running"
    STOPPING = "stopping"
    STOPPED = "stopped"


class Service:
    """Base class: one instance of one service on one cell."""

    name: str = "service"

    def __init__(self, bus: Bus, instance: str) -> None:
        self.bus = bus
        self.cell = bus.cell
        self.instance = instance
        self.state = ServiceState.NEW
        self.started_at = time.monotonic()

    def key(self, endpoint: keys.Endpoint[Any, Any] | keys.Topic[Any]) -> str:
        """This instance's key for one of its own verbs."""
        return endpoint.key(self.cell, self.instance)

    async def start(self) -> None:
        """Declare queryables/subscribers. Raise ``AGError`` to refuse to start with a clear message."""

    async def stop(self) -> None:
        """Release resources (simulators, HTTP clients, child processes)."""

    def health_detail(self) -> dict[str, str | int | float | bool | None]:
        return {}

    async def _health(self, _: HealthRequest) -> HealthReply:
        return HealthReply(
            service=self.name,
            instance=self.instance,
            state=self.state.value,
            uptime_s=round(time.monotonic() - self.started_at, 3),
            detail=self.health_detail(),
        )

    async def launch(self) -> None:
        """Start, then announce: a token only appears once the service can answer."""
        self.state = ServiceState.STARTING
        await self.start()
        self.bus.serve(
            keys.health(self.name).key(self.cell, self.instance), keys.health(self.name), self._health
        )
        self.bus.declare_alive(self.name, self.instance)
        self.state = ServiceState.RUNNING
        log.info("%s/%s running on cell %s", self.name, self.instance, self.cell)

    async def shutdown(self) -> None:
        if self.state in (ServiceState.STOPPING, ServiceState.STOPPED):
            return
        self.state = ServiceState.STOPPING
        try:
            await self.stop()
        finally:
            self.state = ServiceState.STOPPED


PARENT_ENV = "AG_PARENT_PID"


async def _watch_parent(parent: int, stop: asyncio.Event) -> None:
    """Stop when the supervising ``ag up`` is gone (even SIGKILLed): no orphan services."""
    while not stop.is_set():
        if os.getppid() != parent:
            log.warning("supervisor %d is gone: stopping", parent)
            stop.set()
            return
        await asyncio.sleep(0.5)


async def serve_until_stopped(
    service_type: type[Service], zenoh: ZenohSettings, cell: str, instance: str, **kwargs: Any
) -> int:
    """Run one service until SIGINT/SIGTERM; return the process exit status."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)
    parent = os.environ.get(PARENT_ENV)
    watcher = asyncio.create_task(_watch_parent(int(parent), stop)) if parent and parent.isdigit() else None
    bus = await Bus.connect(zenoh, cell)
    service: Service | None = None
    try:
        service = service_type(bus, instance, **kwargs)
        await service.launch()
        await stop.wait()
        log.info("%s/%s stopping", service.name, instance)
        return 0
    except AGError as exc:
        log.error("%s", exc)
        return 2
    finally:
        if watcher is not None:
            watcher.cancel()
        if service is not None:
            await service.shutdown()
        await bus.close()
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(signum)


def run_service(
    service_type: type[Service], zenoh: ZenohSettings, cell: str, instance: str, **kwargs: Any
) -> int:
    return asyncio.run(serve_until_stopped(service_type, zenoh, cell, instance, **kwargs))
