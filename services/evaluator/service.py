"""An evaluator worker as a Zenoh service: answers ``assess`` on ``ag/<cell>/evaluator/<name>/assess``: the view
ranking and assessment questions of a step, and the completion check (``kind == "confirm"``).

The provider (``providers``) is chosen by the evaluator's ``provider``: the oracle mirrors the twin state and
scores from it; ``openai`` asks a VLM over HTTP. Either way the request's shape is checked here first, and a
provider failure becomes an error reply with its code while the worker keeps serving.
"""

from __future__ import annotations

import time

from services.evaluator.providers import OpenAIProvider, OracleProvider, Provider
from shared import keys
from shared.bus import Bus
from shared.cameras import load_views
from shared.config import resolve_path
from shared.errors import ConfigError, MessageError
from shared.messages import AssessReply, AssessRequest
from shared.service import Service
from shared.settings.evaluator import OpenAIEvaluatorConfig, OracleEvaluatorConfig
from shared.settings.project import ProjectConfig

IMAGE_MAGIC = (b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff")


class EvaluatorService(Service):
    name = "evaluator"

    def __init__(self, bus: Bus, instance: str, config: ProjectConfig) -> None:
        super().__init__(bus, instance)
        self.spec = config.evaluator(instance)
        self.views = load_views(resolve_path(config.render.views_file))
        self.provider: Provider
        if isinstance(self.spec, OracleEvaluatorConfig):
            self.provider = OracleProvider(
                bus,
                self.spec,
                self.views,
                config.render.width,
                config.render.height,
                state_wait_s=config.render.state_wait_s,
                scene_timeout_s=config.render.timeout_s,
                inset=config.render.inset.requested(),
            )
        elif isinstance(self.spec, OpenAIEvaluatorConfig):
            self.provider = OpenAIProvider(self.spec)
            if config.render.inset.enabled:
                mute = [t for t in self.provider.templates.values() if not t.describes_inset]
                if mute:
                    raise ConfigError(
                        f"evaluator {instance}: [render.inset] is on but {mute[0].path} has no $inset: the model "
                        "would see an inset its prompt never names (use a v4 template, or [render.inset] "
                        "enabled = false)"
                    )
        else:  # the config union admits nothing else; this guards a future provider added to it only
            raise ConfigError(f"evaluator {instance}: provider {self.spec.provider!r} has no implementation")
        self.calls = 0
        self.errors = 0

    async def start(self) -> None:
        await self.provider.start()
        self.bus.serve(self.key(keys.EVAL_ASSESS), keys.EVAL_ASSESS, self.assess)

    async def stop(self) -> None:
        await self.provider.stop()

    def _check_shape(self, request: AssessRequest) -> None:
        unknown = [v for v in request.views if v not in self.views]
        if unknown:
            raise MessageError(f"AssessRequest.views: unknown view ids {unknown}")
        if len(set(request.views)) != len(request.views):
            raise MessageError(f"AssessRequest.views: view ids must be unique, got {request.views}")
        if not request.images and isinstance(self.spec, OpenAIEvaluatorConfig):
            raise MessageError(
                f"AssessRequest.images: evaluator {self.spec.name} is a VLM and needs the rendered views "
                "(is [fusion] render off? only the oracle answers without images)"
            )
        if request.kind == "view" and (len(request.views) != 1 or len(request.images) > 1):
            raise MessageError(
                "AssessRequest: a 'view' request carries exactly one view and at most one image"
            )
        if request.kind in ("assess", "confirm") and len(request.images) > 1:
            raise MessageError(
                f"AssessRequest: an {request.kind!r} request carries one layout image of its views"
            )
        ids = [s.id for s in request.segments]
        if len(set(ids)) != len(ids):
            raise MessageError(f"AssessRequest.segments: candidate ids must be unique, got {ids}")
        if isinstance(self.spec, OpenAIEvaluatorConfig):
            # A VLM is shown the image: bytes that are not an image would be paid for and answered at random.
            for index, image in enumerate(request.images):
                if not image.startswith(IMAGE_MAGIC):
                    raise MessageError(f"AssessRequest.images[{index}]: not a PNG or JPEG image")

    async def assess(self, request: AssessRequest) -> AssessReply:
        started = time.perf_counter()
        self._check_shape(request)
        try:
            reply = await self.provider.assess(request)
        except Exception:
            self.errors += 1
            raise
        self.calls += 1
        reply.latency_ms = (time.perf_counter() - started) * 1000
        return reply

    def health_detail(self) -> dict[str, str | int | float | bool | None]:
        return {
            "provider": self.spec.provider,
            "calls": self.calls,
            "errors": self.errors,
            **self.provider.health_detail(),
        }
