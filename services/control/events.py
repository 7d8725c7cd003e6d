"""Episode events: recorded in the store, published on Zenoh, streamed to REST clients as server-sent events.

An SSE client first gets every stored event of the episode after its ``Last-Event-ID``, then the live ones, and
the stream ends after the episode's ``finished`` event, so a dashboard that reconnects misses nothing.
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
        self._listeners: dict[str, set[asyncio.Queue[EpisodeEvent]]] = defaultdict(set)

    def publish(self, event: EpisodeEvent) -> None:
        self.store.save_event(event)
        for queue in list(self._listeners.get(event.episode_id, ())):
            queue.put_nowait(event)

    async def stream(self, episode_id: str, after: int, live: bool) -> AsyncIterator[EpisodeEvent | None]:
        """Stored events after ``after``, then live ones until ``finished``; ``None`` is a keep-alive tick."""
        queue: asyncio.Queue[EpisodeEvent] = asyncio.Queue()
        self._listeners[episode_id].add(queue)  # listen before reading the store: nothing falls in between
        try:
            last = after
            for event in self.store.events(episode_id, after):
                last = event.seq
                yield event
                if event.kind == "finished":
                    return
            while live:
                try:
                    event = await asyncio.wait_for(queue.get(), KEEPALIVE_S)
                except TimeoutError:
                    yield None
                    continue
                if event.seq <= last:
                    continue
                last = event.seq
                yield event
                if event.kind == "finished":
                    return
        finally:
            self._listeners[episode_id].discard(queue)
            if not self._listeners[episode_id]:
                del self._listeners[episode_id]


def sse(event: EpisodeEvent | None) -> str:
    if event is None:
        return ": keep-alive\n\n"
    body = json.dumps({"kind": event.kind, "step": event.step, "time": event.time, "data": event.data})
    return f"id: {event.seq}\nevent: {event.kind}\ndata: {body}\n\n"
