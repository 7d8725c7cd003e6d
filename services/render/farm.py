"""The render farm seen from its callers (fusion, benchmarks): live workers, views spread over them, retries.

``RenderFarm`` follows the workers' liveliness tokens (``ag/<cell>/alive/render/*``), splits a request's views
round robin over the live workers and sends every share concurrently. A share that fails (a worker killed or frozen
mid-request, a stale mirror) is retried on another live worker, so losing a worker costs a retry, not the step.
"""

from __future__ import annotations

import asyncio

from shared import keys
from shared.bus import Bus
from shared.errors import AGError, BusError
from shared.messages import RenderRequest, ViewImage
from shared.settings.render import RenderConfig


class RenderFarm:
    def __init__(self, bus: Bus, config: RenderConfig, retries: int) -> None:
        self.bus = bus
        self.config = config
        self.retries = retries
        self.workers: set[str] = set()
        self.retried = 0

    def watch(self) -> None:
        self.bus.watch_alive("render", self._alive)

    def _alive(self, _service: str, instance: str, alive: bool) -> None:
        (self.workers.add if alive else self.workers.discard)(instance)

    async def render(self, template: RenderRequest, views: list[int]) -> dict[int, ViewImage]:
        """All ``views`` of ``template`` (its ``views`` field is replaced per share), keyed by view id."""
        workers = sorted(self.workers)
        if workers:
            count = min(len(workers), len(views))
            shares = [(workers[k], views[k::count]) for k in range(count)]
        else:
            shares = [(None, views)]  # no token seen (yet): any instance that answers
        parts = await asyncio.gather(*(self._share(template, share, worker) for worker, share in shares))
        return {image.view: image for part in parts for image in part}

    async def _share(self, template: RenderRequest, views: list[int], worker: str | None) -> list[ViewImage]:
        message = template.model_copy(update={"views": views})
        tried: set[str] = set()
        last: AGError | None = None
        for attempt in range(self.retries + 1):
            key = (
                keys.RENDER_VIEWS.key(self.bus.cell, worker)
                if worker
                else keys.RENDER_VIEWS.any_instance(self.bus.cell)
            )
            try:
                reply = await self.bus.request(key, keys.RENDER_VIEWS, message, timeout=self.config.timeout_s)
                return reply.images
            except AGError as exc:
                last = exc
                if attempt < self.retries:
                    self.retried += 1
                if worker is not None:
                    tried.add(worker)
                others = sorted(self.workers - tried)
                worker = others[0] if others else None
        raise BusError(f"rendering views {views} failed on every worker tried: {last}")
