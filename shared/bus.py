"""The Zenoh session factory and the asyncio bridge every service and test uses.

zenoh-python 1.x has no async API: its callbacks run on Zenoh's own threads. ``Bus`` bridges them into one asyncio
loop: replies are handed over with ``loop.call_soon_threadsafe`` and queryable handlers run as coroutines on the loop
(``asyncio.run_coroutine_threadsafe``), so service code is plain ``async def`` and never touches a Zenoh thread.

    async with Bus.open(settings, cell="c0") as bus:
        bus.serve(keys.TWIN_FILTER.key("c0", "main"), keys.TWIN_FILTER, handle_filter)
        reply = await bus.request(keys.TWIN_FILTER.key("c0", "main"), keys.TWIN_FILTER, request, timeout=2.0)

Errors raised by a handler become ``reply_err`` with an ``ErrorReply``; the caller gets ``RemoteError``. Every
declared entity is closed by ``Bus.close`` (a queryable left open hangs the process at exit: zenoh-python #434).
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import socket
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import zenoh

from shared.codec import Message, decode, encode
from shared.config import ZenohSettings
from shared.errors import (
    AGError,
    BusError,
    ConfigError,
    MessageError,
    NoResponder,
    RemoteError,
    RequestTimeout,
)
from shared.keys import Endpoint, Topic, alive_key, alive_pattern, parse_alive_key
from shared.messages import ErrorReply

log = logging.getLogger("ag.bus")
Req = TypeVar("Req", bound=Message)
Rep = TypeVar("Rep", bound=Message)
M = TypeVar("M", bound=Message)

CONNECT_ENV = "AG_ZENOH_CONNECT"
LISTEN_ENV = "AG_ZENOH_LISTEN"


def _env_endpoints(name: str) -> list[str] | None:
    value = os.environ.get(name)
    if value is None:
        return None
    return [part.strip() for part in value.split(",") if part.strip()]


# The files a TLS link reads. Zenoh only finds a missing one when it dials, and a client that retries forever
# (deploy/zenoh/secure/client.json5) would then wait in silence: check them when the config is built.
TLS_FILES = (
    "root_ca_certificate",
    "connect_certificate",
    "connect_private_key",
    "listen_certificate",
    "listen_private_key",
)


def _check_tls_files(config: zenoh.Config, source: str) -> None:
    try:
        tls = json.loads(config.get_json("transport/link/tls"))
    except zenoh.ZError:  # this Zenoh build has no TLS section: there are no TLS files to check
        return
    for key in TLS_FILES:
        path = tls.get(key) if isinstance(tls, dict) else None
        if path and not os.access(path, os.R_OK):
            why = "does not exist" if not os.path.exists(path) else "is not readable by this user"
            raise ConfigError(f"{source}: transport/link/tls/{key}: {path} {why}")


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port free right now on ``host`` (Zenoh cannot report the port it picked for ``:0``; docs/zenoh.md)."""
    with socket.socket() as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """Build the Zenoh config: a JSON5 base file (``ZENOH_CONFIG`` or ``config_file``), then our explicit keys."""
    base_file = os.environ.get("ZENOH_CONFIG") or settings.config_file
    if base_file:
        try:
            config = zenoh.Config.from_file(base_file)
        except Exception as exc:  # zenoh raises ZError for a missing file, bad JSON5 or an unknown key
            raise ConfigError(f"{base_file}: not a valid Zenoh config: {exc}") from None
        _check_tls_files(config, base_file)
    else:
        config = zenoh.Config()
    explicit = settings.model_fields_set if base_file else set(type(settings).model_fields)
    connect = _env_endpoints(CONNECT_ENV)
    listen = _env_endpoints(LISTEN_ENV)
    if "mode" in explicit:
        config.insert_json5("mode", json.dumps(settings.mode))
    if connect is not None or "connect" in explicit:
        config.insert_json5(
            "connect/endpoints", json.dumps(connect if connect is not None else settings.connect)
        )
    if listen is not None or ("listen" in explicit and settings.mode == "peer"):
        config.insert_json5("listen/endpoints", json.dumps(listen if listen is not None else settings.listen))
    if "multicast_scouting" in explicit:
        config.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    if "rpc_over_shm" in explicit and not settings.rpc_over_shm:
        config.insert_json5("transport/shared_memory/transport_optimization/messages", '["put"]')
    # Unset, the base file's lease (or Zenoh's 10 s) stays; keep-alives go at a quarter of it (tx/keep_alive = 4).
    if settings.lease_s is not None:
        config.insert_json5("transport/link/tx/lease", json.dumps(round(settings.lease_s * 1000)))
    return config


@dataclass
class Outcome:
    """One reply of a fan-out ``request_all``: either ``value`` or ``error`` is set."""

    key: str
    value: Message | None = None
    error: AGError | None = None


Handler = Callable[[Any], Awaitable[Message]]


class Bus:
    """One Zenoh session bridged into the running asyncio loop."""

    def __init__(self, session: zenoh.Session, cell: str, loop: asyncio.AbstractEventLoop) -> None:
        self.session = session
        self.cell = cell
        self._loop = loop
        self._entities: list[Any] = []
        self._tasks: set[asyncio.Future[Any]] = set()
        self._closed = False
        self._presence: Presence | None = None

    # ------------------------------------------------------------------------------------------ lifecycle
    @classmethod
    async def connect(cls, settings: ZenohSettings, cell: str) -> Bus:
        config = zenoh_config(settings)
        # zenoh.open blocks while it dials the connect endpoints; keep the loop responsive meanwhile.
        try:
            session = await asyncio.to_thread(zenoh.open, config)
        except zenoh.ZError as exc:  # an endpoint that cannot be listened on or dialled
            raise BusError(
                f"cannot open a Zenoh session (mode {settings.mode}, connect {settings.connect}, "
                f"listen {settings.listen}): {exc}"
            ) from None
        return cls(session, cell, asyncio.get_running_loop())

    @classmethod
    def open(cls, settings: ZenohSettings, cell: str) -> _BusContext:
        return _BusContext(settings, cell)

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for future in list(self._tasks):
            future.cancel()
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except Exception as exc:  # an entity of a session that already lost its runtime
                log.debug("undeclare failed: %s", exc)
        self._entities.clear()
        await asyncio.to_thread(self.session.close)

    @property
    def closed(self) -> bool:
        return self._closed

    # ------------------------------------------------------------------------------------------- serving
    def serve(self, key: str, endpoint: Endpoint[Req, Rep], handler: Callable[[Req], Awaitable[Rep]]) -> None:
        """Answer queries on ``key``: decode as ``endpoint.request``, await ``handler``, reply or ``reply_err``."""

        def on_query(query: zenoh.Query) -> None:
            if self._closed or self._loop.is_closed():
                return
            try:
                future = asyncio.run_coroutine_threadsafe(
                    self._answer(key, endpoint, handler, query), self._loop
                )
            except RuntimeError:  # loop shutting down
                return
            self._tasks.add(future)  # type: ignore[arg-type]
            future.add_done_callback(self._tasks.discard)  # type: ignore[arg-type]

        self._entities.append(self.session.declare_queryable(key, on_query))

    async def _answer(
        self, key: str, endpoint: Endpoint[Req, Rep], handler: Handler, query: zenoh.Query
    ) -> None:
        with query:
            try:
                payload = query.payload
                if payload is None:
                    raise MessageError(f"{endpoint.request.__name__} expected, the query carried no payload")
                request = decode(payload.to_bytes(), endpoint.request)
                reply = await handler(request)
                if not isinstance(reply, endpoint.reply):
                    raise TypeError(
                        f"handler for {key} returned {type(reply).__name__}, not {endpoint.reply.__name__}"
                    )
                query.reply(key, encode(reply))
            except asyncio.CancelledError:
                query.reply_err(
                    encode(ErrorReply(code="unavailable", message=f"{key}: service is shutting down"))
                )
                raise
            except AGError as exc:
                log.info("%s: %s: %s", key, exc.code, exc.message)
                query.reply_err(encode(ErrorReply(code=exc.code, message=exc.message)))
            except Exception as exc:
                log.exception("%s: handler failed", key)
                query.reply_err(encode(ErrorReply(code="internal", message=f"{type(exc).__name__}: {exc}")))

    def publish(self, key: str, topic: Topic[M], message: M) -> None:
        if not isinstance(message, topic.message):
            raise TypeError(f"{key} carries {topic.message.__name__}, not {type(message).__name__}")
        # BLOCK: state publications must arrive (DROP lost 12-35% of a burst here, docs/zenoh.md).
        self.session.put(key, encode(message), congestion_control=zenoh.CongestionControl.BLOCK)

    def publish_raw(self, key: str, message: Message) -> None:
        self.session.put(key, encode(message), congestion_control=zenoh.CongestionControl.BLOCK)

    def subscribe(
        self, key: str, message_type: type[M], handler: Callable[[str, M], Awaitable[None]]
    ) -> None:
        """Run ``handler(key, message)`` on the loop for every sample; undecodable samples are logged and skipped."""

        def on_sample(sample: zenoh.Sample) -> None:
            if self._closed or self._loop.is_closed():
                return
            sample_key = str(sample.key_expr)
            try:
                message = decode(sample.payload.to_bytes(), message_type)
            except MessageError as exc:
                log.warning("%s: dropped a bad sample: %s", sample_key, exc)
                return
            try:
                asyncio.run_coroutine_threadsafe(handler(sample_key, message), self._loop)
            except RuntimeError:
                return

        self._entities.append(self.session.declare_subscriber(key, on_sample))

    # ------------------------------------------------------------------------------------------ querying
    async def request(self, key: str, endpoint: Endpoint[Req, Rep], message: Req, timeout: float) -> Rep:
        """Query one responder of ``key``; raise ``RequestTimeout``, ``NoResponder`` or ``RemoteError``."""
        outcomes = await self._get(key, endpoint, message, timeout, fan_out=False)
        if not outcomes:
            raise NoResponder(f"{key}: no service answered within {timeout:.1f} s (is it running?)")
        first = outcomes[0]
        if first.error is not None:
            raise first.error
        return first.value  # type: ignore[return-value]  # an Outcome has its value or its error

    async def request_all(
        self, pattern: str, endpoint: Endpoint[Req, Rep], message: Req, timeout: float
    ) -> list[Outcome]:
        """Fan out to every queryable matching ``pattern`` (target ALL, no consolidation): one outcome per reply."""
        return await self._get(pattern, endpoint, message, timeout, fan_out=True)

    async def _get(
        self, key: str, endpoint: Endpoint[Any, Any], message: Message, timeout: float, fan_out: bool
    ) -> list[Outcome]:
        if self._closed:
            raise NoResponder("the bus is closed")
        if not isinstance(message, endpoint.request):
            raise TypeError(f"{key} takes {endpoint.request.__name__}, not {type(message).__name__}")
        loop = self._loop
        done: asyncio.Future[None] = loop.create_future()
        replies: list[Outcome] = []

        def on_reply(reply: zenoh.Reply) -> None:
            outcome = self._outcome(key, endpoint, reply)
            loop.call_soon_threadsafe(replies.append, outcome)

        def on_done() -> None:
            loop.call_soon_threadsafe(lambda: done.done() or done.set_result(None))

        cancel = zenoh.CancellationToken()
        self.session.get(
            key,
            zenoh.handlers.Callback(on_reply, on_done),
            payload=encode(message),
            target=zenoh.QueryTarget.ALL if fan_out else zenoh.QueryTarget.BEST_MATCHING,
            consolidation=zenoh.ConsolidationMode.NONE if fan_out else zenoh.ConsolidationMode.AUTO,
            timeout=timeout,
            cancellation_token=cancel,
        )
        try:
            await done
        except asyncio.CancelledError:
            cancel.cancel()
            raise
        timed_out = [o for o in replies if isinstance(o.error, RequestTimeout)]
        real = [o for o in replies if not isinstance(o.error, RequestTimeout)]
        if not real and timed_out:
            return [timed_out[0]]
        return real

    @staticmethod
    def _outcome(key: str, endpoint: Endpoint[Any, Any], reply: zenoh.Reply) -> Outcome:
        if reply.ok is not None:
            sample = reply.ok
            try:
                return Outcome(str(sample.key_expr), value=decode(sample.payload.to_bytes(), endpoint.reply))
            except MessageError as exc:
                return Outcome(str(sample.key_expr), error=exc)
        raw = reply.err.payload.to_bytes()
        if raw == b"Timeout":
            return Outcome(key, error=RequestTimeout(f"{key}: no reply before the deadline"))
        try:
            err = decode(raw, ErrorReply)
            return Outcome(key, error=RemoteError(key, err.code, err.message))
        except MessageError:
            return Outcome(key, error=RemoteError(key, "internal", raw.decode("utf-8", "replace")[:500]))

    # --------------------------------------------------------------------------------------- liveliness
    def declare_alive(self, service: str, instance: str) -> None:
        self._entities.append(
            self.session.liveliness().declare_token(alive_key(self.cell, service, instance))
        )

    async def alive(self, service: str | None = None, timeout: float = 1.0) -> list[tuple[str, str]]:
        """(service, instance) of every live token, optionally of one service."""
        pattern = alive_pattern(self.cell, service)
        replies = await asyncio.to_thread(
            lambda: list(self.session.liveliness().get(pattern, timeout=timeout))
        )
        found = []
        for reply in replies:
            if reply.ok is not None:
                try:
                    found.append(parse_alive_key(str(reply.ok.key_expr)))
                except ValueError:
                    continue
        return sorted(set(found))

    def presence(self) -> Presence:
        """The live service instances of this cell (one liveliness subscription, declared on first use)."""
        if self._presence is None:
            self._presence = Presence()
            self.watch_alive(None, self._presence.update)
        return self._presence

    async def request_while_alive(
        self,
        key: str,
        endpoint: Endpoint[Req, Rep],
        message: Req,
        timeout: float,
        service: str,
        instance: str,
    ) -> Rep:
        """``request``, given up as ``NoResponder`` as soon as the serving instance's liveliness token goes (it died
        mid-request: its reply will never come) instead of at the deadline."""
        gone = self.presence().gone(service, instance)
        ask = asyncio.ensure_future(self.request(key, endpoint, message, timeout))
        try:
            await asyncio.wait({ask, gone}, return_when=asyncio.FIRST_COMPLETED)
            if not ask.done():
                ask.cancel()
                raise NoResponder(
                    f"{key}: {service}/{instance} went away during the request (liveliness token gone)"
                )
            return ask.result()
        finally:
            gone.cancel()
            if not ask.done():
                ask.cancel()

    def watch_alive(self, service: str | None, on_change: Callable[[str, str, bool], None]) -> None:
        """Call ``on_change(service, instance, alive)`` on the loop for tokens appearing/disappearing (with history)."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                svc, inst = parse_alive_key(str(sample.key_expr))
            except ValueError:
                return
            alive = sample.kind == zenoh.SampleKind.PUT
            if not self._loop.is_closed():
                self._loop.call_soon_threadsafe(on_change, svc, inst, alive)

        self._entities.append(
            self.session.liveliness().declare_subscriber(
                alive_pattern(self.cell, service), on_sample, history=True
            )
        )


class Presence:
    """Which service instances hold a liveliness token, kept current by one subscription per bus (``Bus.presence``).

    ``gone(service, instance)`` is a future that completes when that instance's token disappears (its session
    closed or its process died: under 10 ms; a frozen process only after the 10 s lease, docs/zenoh.md), so a caller
    waiting on its reply learns at once that none will come.
    """

    def __init__(self) -> None:
        self.alive: set[tuple[str, str]] = set()
        self._gone: dict[tuple[str, str], list[asyncio.Future[None]]] = {}

    def update(self, service: str, instance: str, alive: bool) -> None:
        key = (service, instance)
        if alive:
            self.alive.add(key)
            return
        self.alive.discard(key)
        for future in self._gone.pop(key, []):
            if not future.done():
                future.set_result(None)

    def has(self, service: str, instance: str) -> bool:
        return (service, instance) in self.alive

    def gone(self, service: str, instance: str) -> asyncio.Future[None]:
        """Completes when the instance's token disappears; cancel it when no longer needed (it then unregisters)."""
        key = (service, instance)
        future: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._gone.setdefault(key, []).append(future)
        future.add_done_callback(lambda done: self._forget(key, done))
        return future

    def _forget(self, key: tuple[str, str], future: asyncio.Future[None]) -> None:
        waiting = self._gone.get(key)
        if waiting is not None and future in waiting:
            waiting.remove(future)
            if not waiting:
                del self._gone[key]


class _BusContext:
    def __init__(self, settings: ZenohSettings, cell: str) -> None:
        self._settings = settings
        self._cell = cell
        self._bus: Bus | None = None

    async def __aenter__(self) -> Bus:
        self._bus = await Bus.connect(self._settings, self._cell)
        return self._bus

    async def __aexit__(self, *exc: object) -> None:
        if self._bus is not None:
            await self._bus.close()
