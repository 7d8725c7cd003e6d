"""Fusion as a Zenoh service: ``decide`` spreads renders over the live render workers and asks every evaluator;
``confirm`` is the completion check after a completion signal ([control] confirm_completion)."""

from __future__ import annotations

from services.fusion.decider import Decider
from services.render.farm import RenderFarm
from shared import keys
from shared.bus import Bus
from shared.cameras import load_views
from shared.config import resolve_path
from shared.errors import MessageError
from shared.messages import (
    AssessReply,
    AssessRequest,
    ConfirmReply,
    ConfirmRequest,
    DecideReply,
    DecideRequest,
    RenderRequest,
    ViewImage,
)
from shared.service import Service
from shared.settings.project import ProjectConfig


class FusionService(Service):
    name = "fusion"

    def __init__(self, bus: Bus, instance: str, config: ProjectConfig) -> None:
        super().__init__(bus, instance)
        self.project = config
        self.config = config.fusion
        self.render_config = config.render
        self.view_ids = sorted(load_views(resolve_path(config.render.views_file)))
        self.evaluator_timeouts = {e.name: e.timeout_s for e in config.evaluators}
        self.farm = RenderFarm(bus, config.render, self.config.render_retries)
        self.decider = Decider(
            self.config, self.view_ids, self.render, self.ask, insets=self.render_config.inset.per_view()
        )
        self.decisions = 0
        self.confirmations = 0

    async def start(self) -> None:
        self.farm.watch()
        self.bus.serve(self.key(keys.FUSION_DECIDE), keys.FUSION_DECIDE, self.decide)
        self.bus.serve(self.key(keys.FUSION_CONFIRM), keys.FUSION_CONFIRM, self.confirm)

    def _check_evaluators(self, request: DecideRequest | ConfirmRequest) -> None:
        unknown = [e for e in request.evaluators if e not in self.evaluator_timeouts]
        if unknown:
            raise MessageError(
                f"{type(request).__name__}.evaluators: not configured: {unknown} "
                f"(configured: {sorted(self.evaluator_timeouts)})"
            )

    async def decide(self, request: DecideRequest) -> DecideReply:
        self._check_evaluators(request)
        if request.task.marks and not (self.config.render and self.render_config.marks):
            # The prompt names only the Set-of-Mark numbers the views show: none are drawn here.
            request = request.model_copy(update={"task": request.task.model_copy(update={"marks": []})})
        reply = await self.decider.decide(request)
        self.decisions += 1
        return reply

    async def confirm(self, request: ConfirmRequest) -> ConfirmReply:
        """The completion check: the active views of ``version`` drawn without candidates, one question each."""
        self._check_evaluators(request)
        if not request.task.stages:
            raise MessageError(
                "ConfirmRequest.task.stages: the task's stages are needed to name an unfinished one"
            )
        if request.task.marks and not (self.config.render and self.render_config.marks):
            request = request.model_copy(update={"task": request.task.model_copy(update={"marks": []})})
        views = self.decider.start_views(request.active_views)
        images: dict[int, ViewImage] = {}
        if self.config.render:
            template = RenderRequest(
                episode_id=request.episode_id,
                version=request.version,
                views=views,
                segments=[],
                width=self.render_config.width,
                height=self.render_config.height,
                marks=self.render_config.marks,
            )
            images = await self.farm.render(template, views)
        reply = await self.decider.confirm(request, views, images)
        self.confirmations += 1
        return reply

    # ------------------------------------------------------------------------------------- render farm
    async def render(self, request: DecideRequest, views: list[int]) -> dict[int, ViewImage]:
        template = RenderRequest(
            episode_id=request.episode_id,
            version=request.version,
            views=views,
            segments=request.segments,
            width=self.render_config.width,
            height=self.render_config.height,
            marks=self.render_config.marks,
            axes=request.axes,
            inset=self.render_config.inset.requested(),
        )
        return await self.farm.render(template, views)

    # -------------------------------------------------------------------------------------- evaluators
    async def ask(self, evaluator: str, request: AssessRequest) -> AssessReply:
        key = keys.EVAL_ASSESS.key(self.cell, evaluator)
        return await self.bus.request(
            key, keys.EVAL_ASSESS, request, timeout=self.evaluator_timeouts[evaluator]
        )

    def health_detail(self) -> dict[str, str | int | float | bool | None]:
        return {
            "decisions": self.decisions,
            "confirmations": self.confirmations,
            "render_workers": len(self.farm.workers),
            "render_retries": self.farm.retried,
        }
