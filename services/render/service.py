"""A render worker as a Zenoh service: mirrors the twin's state by version and serves ``views`` requests."""

from __future__ import annotations

import time

from services.render.renderer import SceneMirror
from shared import keys
from shared.bus import Bus
from shared.cameras import WRIST_VIEW, load_views
from shared.config import resolve_path
from shared.errors import MessageError, StaleStateError
from shared.messages import RenderReply, RenderRequest, SceneSpec, TwinState, ViewImage
from shared.mirror import StateFollower
from shared.service import SerialWorker, Service
from shared.settings.project import ProjectConfig


class RenderService(Service):
    name = "render"

    def __init__(self, bus: Bus, instance: str, config: ProjectConfig) -> None:
        super().__init__(bus, instance)
        self.config = config.render
        self.views = load_views(resolve_path(self.config.views_file))
        self.mirror = SceneMirror(self.config.renderer)
        # PyBullet is not thread-safe: loading, applying and drawing all run on this one thread.
        self._worker = SerialWorker("render-sim")
        self.follower = StateFollower(
            bus,
            wait_s=self.config.state_wait_s,
            timeout_s=self.config.timeout_s,
            on_scene=self._load_scene,
            on_state=self._apply_state,
        )
        self.rendered = 0

    async def start(self) -> None:
        self.follower.start()
        self.bus.serve(self.key(keys.RENDER_VIEWS), keys.RENDER_VIEWS, self.render)

    async def stop(self) -> None:
        await self._worker.run(self.mirror.close)
        self._worker.shutdown()

    async def _load_scene(self, scene: SceneSpec) -> None:
        await self._worker.run(self.mirror.load, scene)

    async def _apply_state(self, state: TwinState) -> None:
        await self._worker.run(self.mirror.apply, state)

    async def render(self, request: RenderRequest) -> RenderReply:
        started = time.perf_counter()
        unknown = [v for v in request.views if v != WRIST_VIEW and v not in self.views]
        if unknown:
            raise MessageError(
                f"RenderRequest.views: unknown view ids {unknown} (known: {sorted(self.views)}, "
                f"and {WRIST_VIEW} for the wrist camera)"
            )
        await self.follower.get(request.version, request.episode_id)

        def draw() -> list[ViewImage]:
            # The mirror shows only the newest state it was given; a newer one may have arrived meanwhile.
            if self.mirror.version != request.version:
                raise StaleStateError(
                    f"render worker {self.instance} shows state v{self.mirror.version}, not the requested v{request.version}"
                )
            return [
                ViewImage(
                    view=view,
                    png=self.mirror.render(
                        self.mirror.wrist(self.config.wrist) if view == WRIST_VIEW else self.views[view],
                        request.width,
                        request.height,
                        request.segments,
                        request.marks,
                        request.axes,
                        tcp_ring=view != WRIST_VIEW,
                        inset=request.inset if view != WRIST_VIEW else None,
                    ),
                    width=request.width,
                    height=request.height,
                )
                for view in request.views
            ]

        images = await self._worker.run(draw)
        self.rendered += len(images)
        return RenderReply(
            version=request.version,
            worker=self.instance,
            images=images,
            elapsed_ms=(time.perf_counter() - started) * 1000,
        )

    def health_detail(self) -> dict[str, str | int | float | bool | None]:
        return {
            "version": self.mirror.version,
            "renderer": self.mirror.renderer_name,
            "rendered": self.rendered,
        }
