"""Episode events: recorded in the store, published on Zenoh, streamed to REST clients as server-sent events.

An SSE client first gets every stored event of the episode after its ``Last-Event-ID``, then the live ones, and
the stream ends after the episode's ``finished`` event, so a dashboard that reconnects misses nothing. A live event
is encoded once, when it is published, and the same bytes go to every listener (100 dashboards cost one encoding).
"""

from __future__ import annotations

import asyncio
import json
from collections import defaultdict
from collections.abc import AsyncIterator

from services.control.store import EpisodeStore
from shared.messages import EpisodeEvent

KEEPALIVE_S = 15.0


class EventHub:
    def __init__(self, store: EpisodeStore) -> None:
        self.store = store
        self._listeners: dict[str, set[asyncio.Queue[tuple[EpisodeEvent, bytes]]]] = defaultdict(set)

    def publish(self, event: EpisodeEvent) -> None:
        self.store.save_event(event)
        listeners = self._listeners.get(event.episode_id)
        if listeners:
            encoded = sse(event)
            for queue in list(listeners):
                queue.put_nowait((event, encoded))

    async def stream(self, episode_id: str, after: int, live: bool) -> AsyncIterator[bytes]:
        """Stored events after ``after``, then live ones until ``finished``, each as its server-sent-event text;
        a keep-alive comment every ``KEEPALIVE_S`` without one."""
        queue: asyncio.Queue[tuple[EpisodeEvent, bytes]] = asyncio.Queue()
        self._listeners[episode_id].add(queue)  # listen before reading the store: nothing falls in between
        try:
            last = after
            for event in self.store.events(episode_id, after):
                last = event.seq
                yield sse(event)
                if event.kind == "finished":
                    return
            while live:
                try:
                    event, encoded = await asyncio.wait_for(queue.get(), KEEPALIVE_S)
                except TimeoutError:
                    yield KEEPALIVE
                    continue
                if event.seq <= last:
                    continue
                last = event.seq
                yield encoded
                if event.kind == "finished":
                    return
        finally:
            self._listeners[episode_id].discard(queue)
            if not self._listeners[episode_id]:
                del self._listeners[episode_id]


KEEPALIVE = b": keep-alive\n\n"


def sse(event: EpisodeEvent) -> bytes:
    body = json.dumps({"kind": event.kind, "step": event.step, "time": event.time, "data": event.data})
    return f"id: {event.seq}\nevent: {event.kind}\ndata: {body}\n\n".encode()
