"""An evaluator worker as a Zenoh service: answers ``assess`` on ``ag/<cell>/evaluator/<name>/assess``."""

from __future__ import annotations

import asyncio
import time

from services.config import ProjectConfig
from services.evaluator.oracle import Oracle
from shared import keys, tasks
from shared.bus import Bus
from shared.cameras import load_views
from shared.config import resolve_path
from shared.errors import MessageError
from shared.messages import AssessReply, AssessRequest, Usage
from shared.mirror import StateFollower
from shared.service import Service


class EvaluatorService(Service):
    name = "evaluator"

    def __init__(self, bus: Bus, instance: str, config: ProjectConfig) -> None:
        super().__init__(bus, instance)
        self.spec = config.evaluator(instance)
        self.views = load_views(resolve_path(config.render.views_file))
        self.oracle = Oracle(self.spec, self.views, config.render.width, config.render.height)
        # The oracle reads privileged state: it mirrors the twin like a render worker does.
        self.follower = StateFollower(
            bus, wait_s=config.render.state_wait_s, timeout_s=config.render.timeout_s
        )
        self.calls = 0

    async def start(self) -> None:
        self.follower.start()
        self.bus.serve(self.key(keys.EVAL_ASSESS), keys.EVAL_ASSESS, self.assess)

    def _check_shape(self, request: AssessRequest) -> None:
        unknown = [v for v in request.views if v not in self.views]
        if unknown:
            raise MessageError(f"AssessRequest.views: unknown view ids {unknown}")
        if request.kind == "view" and (len(request.views) != 1 or len(request.images) != 1):
            raise MessageError("AssessRequest: a 'view' request carries exactly one view and one image")
        if request.kind == "assess" and len(request.images) != 1:
            raise MessageError("AssessRequest: an 'assess' request carries one layout image of its views")
        ids = [s.id for s in request.segments]
        if len(set(ids)) != len(ids):
            raise MessageError(f"AssessRequest.segments: candidate ids must be unique, got {ids}")

    async def assess(self, request: AssessRequest) -> AssessReply:
        started = time.perf_counter()
        self._check_shape(request)
        scene, state = await self.follower.get(request.version, request.episode_id)
        task = tasks.load_task(scene.task)
        if self.spec.latency_s > 0:
            await asyncio.sleep(self.spec.latency_s)
        reply = await asyncio.to_thread(self.oracle.assess, request, task, scene, state)
        self.calls += 1
        reply.usage = Usage(calls=1)
        reply.latency_ms = (time.perf_counter() - started) * 1000
        return reply

    def health_detail(self) -> dict[str, str | int | float | bool | None]:
        return {"provider": self.spec.provider, "calls": self.calls}
