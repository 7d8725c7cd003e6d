"""A light HTTP/1.1 load client for ``ag bench api``: keep-alive connections over asyncio streams.

httpx costs the load generator more than the server it measures: with 150 connections in one pool, every request
scans the whole pool (httpcore's ``_assign_requests_to_connections``), and on two shared cores the generator's
own event loop saturates, so the latency it reports is mostly its own queueing (README of ``services/control``,
"Under load"). This client writes a prebuilt request on its own connection and reads the status line, the headers
and the body (``Content-Length`` or chunked) itself: the latency is still end to end, as a client sees it, from
the request's first byte written to the response's last byte read.

    async with await RawConnection.open("127.0.0.1", 8080) as conn:
        status, body = await conn.get("/episodes/abc")
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable


class HTTPLoadError(Exception):
    """A malformed or cut-off response: counted as an error by the bench, never retried."""


class RawConnection:
    """One keep-alive HTTP/1.1 connection; its requests go one after another, never pipelined."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, host: str) -> None:
        self.reader = reader
        self.writer = writer
        self.host = host

    @classmethod
    async def open(cls, host: str, port: int) -> RawConnection:
        reader, writer = await asyncio.open_connection(host, port, limit=1 << 20)
        return cls(reader, writer, f"{host}:{port}")

    async def __aenter__(self) -> RawConnection:
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.writer.close()

    def request_bytes(self, path: str, accept: str = "application/json") -> bytes:
        return f"GET {path} HTTP/1.1\r\nHost: {self.host}\r\nAccept: {accept}\r\n\r\n".encode()

    async def _head(self) -> tuple[int, dict[bytes, bytes]]:
        try:
            raw = await self.reader.readuntil(b"\r\n\r\n")
        except asyncio.IncompleteReadError:
            raise HTTPLoadError("the server closed the connection before answering") from None
        lines = raw.split(b"\r\n")
        parts = lines[0].split(b" ", 2)
        if len(parts) < 2 or not parts[0].startswith(b"HTTP/1.") or not parts[1].isdigit():
            raise HTTPLoadError(f"not an HTTP/1.1 status line: {lines[0][:80]!r}")
        headers = {}
        for line in lines[1:]:
            name, sep, value = line.partition(b":")
            if sep:
                headers[name.strip().lower()] = value.strip()
        return int(parts[1]), headers

    async def _chunks(self, on_chunk: Callable[[bytes], bool]) -> None:
        """Chunked transfer coding: ``on_chunk`` gets each chunk's data and returns False to stop reading."""
        while True:
            size_line = await self.reader.readuntil(b"\r\n")
            size = int(size_line.split(b";", 1)[0], 16)
            if size == 0:
                await self.reader.readuntil(b"\r\n")  # no trailers are sent by uvicorn
                return
            data = await self.reader.readexactly(size + 2)
            if not on_chunk(data[:-2]):
                return

    async def get(self, path: str) -> tuple[int, bytes]:
        """One request on this connection: the status and the whole body."""
        self.writer.write(self.request_bytes(path))
        status, headers = await self._head()
        length = headers.get(b"content-length")
        if length is not None:
            return status, await self.reader.readexactly(int(length))
        if headers.get(b"transfer-encoding", b"").lower() != b"chunked":
            raise HTTPLoadError(
                f"{path}: neither Content-Length nor chunked (a keep-alive response must be one)"
            )
        body: list[bytes] = []
        await self._chunks(lambda data: body.append(data) is None)
        return status, b"".join(body)

    async def stream_events(self, path: str, stop: asyncio.Event, seen: list[int]) -> None:
        """Read a server-sent-event stream until it ends or ``stop`` is set, counting its events in ``seen[0]`` as
        they come (the count stays right when the reader is cancelled)."""
        self.writer.write(self.request_bytes(path, accept="text/event-stream"))
        status, headers = await self._head()
        if status != 200 or headers.get(b"transfer-encoding", b"").lower() != b"chunked":
            raise HTTPLoadError(f"{path}: status {status}, not a chunked event stream")

        def on_chunk(data: bytes) -> bool:
            # Each chunk is whole events ("id: N\nevent: kind\ndata: ...\n\n") or a keep-alive comment.
            seen[0] += data.count(b"\nevent: ") + data.startswith(b"event: ")
            return not stop.is_set()

        await self._chunks(on_chunk)


class LoopLag:
    """How late this process's event loop wakes a 10 ms sleeper: the share of a measured latency that is the load
    generator's own queueing rather than the server's."""

    PERIOD_S = 0.01

    def __init__(self) -> None:
        self.lags_ms: list[float] = []

    async def run(self, stop: asyncio.Event) -> None:
        while not stop.is_set():
            started = time.perf_counter()
            await asyncio.sleep(self.PERIOD_S)
            self.lags_ms.append(max(0.0, (time.perf_counter() - started - self.PERIOD_S) * 1000))
