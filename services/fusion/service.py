"""Fusion as a Zenoh service: ``decide`` spreads renders over the live render workers and asks every evaluator."""

from __future__ import annotations

import asyncio

from services.config import ProjectConfig
from services.fusion.decider import Decider
from shared import keys
from shared.bus import Bus
from shared.cameras import load_views
from shared.config import resolve_path
from shared.errors import AGError, BusError, MessageError
from shared.messages import AssessReply, AssessRequest, DecideReply, DecideRequest, RenderRequest, ViewImage
from shared.service import Service


class FusionService(Service):
    name = "fusion"

    def __init__(self, bus: Bus, instance: str, config: ProjectConfig) -> None:
        super().__init__(bus, instance)
        self.project = config
        self.config = config.fusion
        self.render_config = config.render
        self.view_ids = sorted(load_views(resolve_path(config.render.views_file)))
        self.evaluator_timeouts = {e.name: e.timeout_s for e in config.evaluators}
        self.render_workers: set[str] = set()
        self.decider = Decider(self.config, self.view_ids, self.render, self.ask)
        self.decisions = 0

    async def start(self) -> None:
        self.bus.watch_alive("render", self._render_alive)
        self.bus.serve(self.key(keys.FUSION_DECIDE), keys.FUSION_DECIDE, self.decide)

    def _render_alive(self, _service: str, instance: str, alive: bool) -> None:
        if alive:
            self.render_workers.add(instance)
        else:
            self.render_workers.discard(instance)

    async def decide(self, request: DecideRequest) -> DecideReply:
        unknown = [e for e in request.evaluators if e not in self.evaluator_timeouts]
        if unknown:
            raise MessageError(
                f"DecideRequest.evaluators: not configured: {unknown} (configured: {sorted(self.evaluator_timeouts)})"
            )
        reply = await self.decider.decide(request)
        self.decisions += 1
        return reply

    # ------------------------------------------------------------------------------------- render farm
    async def render(self, request: DecideRequest, views: list[int]) -> dict[int, ViewImage]:
        """Spread ``views`` over the live workers (round robin); a failed share is retried on another worker."""
        workers = sorted(self.render_workers)
        if not workers:
            shares = [(None, views)]
        else:
            shares = [
                (workers[k % len(workers)], views[k :: len(workers)])
                for k in range(min(len(workers), len(views)))
            ]
        results = await asyncio.gather(
            *(self._render_share(request, share, worker) for worker, share in shares)
        )
        images: dict[int, ViewImage] = {}
        for part in results:
            images.update(part)
        return images

    async def _render_share(
        self, request: DecideRequest, views: list[int], worker: str | None
    ) -> dict[int, ViewImage]:
        message = RenderRequest(
            episode_id=request.episode_id,
            version=request.version,
            views=views,
            segments=request.segments,
            width=self.render_config.width,
            height=self.render_config.height,
            marks=self.render_config.marks,
            axes=request.axes,
        )
        tried: set[str] = set()
        last: AGError | None = None
        for _ in range(self.config.render_retries + 1):
            key = (
                keys.RENDER_VIEWS.key(self.cell, worker)
                if worker
                else keys.RENDER_VIEWS.any_instance(self.cell)
            )
            try:
                reply = await self.bus.request(
                    key, keys.RENDER_VIEWS, message, timeout=self.render_config.timeout_s
                )
                return {image.view: image for image in reply.images}
            except AGError as exc:
                last = exc
                if worker is not None:
                    tried.add(worker)
                others = sorted(self.render_workers - tried)
                worker = others[0] if others else None
        raise BusError(f"rendering views {views} failed on every worker tried: {last}")

    # -------------------------------------------------------------------------------------- evaluators
    async def ask(self, evaluator: str, request: AssessRequest) -> AssessReply:
        key = keys.EVAL_ASSESS.key(self.cell, evaluator)
        return await self.bus.request(
            key, keys.EVAL_ASSESS, request, timeout=self.evaluator_timeouts[evaluator]
        )

    def health_detail(self) -> dict[str, str | int | float | bool | None]:
        return {"decisions": self.decisions, "render_workers": len(self.render_workers)}
