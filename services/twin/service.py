"""The twin as a Zenoh service: reset, filter, validate and scene queryables; state publications."""

from __future__ import annotations

import asyncio
import time
from typing import Any

from services.twin.resync import ObservationBuffer
from services.twin.twin import DigitalTwin
from shared import keys, tokens
from shared.bus import Bus
from shared.errors import StateError
from shared.messages import (
    CaptureReply,
    CaptureRequest,
    FilterReply,
    FilterRequest,
    PerceptionFrame,
    ResetReply,
    ResetRequest,
    ResyncReply,
    ResyncRequest,
    RollbackReply,
    RollbackRequest,
    SceneReply,
    SceneRequest,
    ValidateReply,
    ValidateRequest,
)
from shared.service import SerialWorker, Service
from shared.settings.project import ProjectConfig

# A capture request's deadline beyond the wait it grants the source: the reply's own way back.
CAPTURE_SLACK_S = 1.0


class TwinService(Service):
    name = "twin"

    def __init__(self, bus: Bus, instance: str, config: ProjectConfig) -> None:
        super().__init__(bus, instance)
        self.config = config
        self.twin = DigitalTwin(config.twin, bus.cell, tokens.load_secret(config.security))
        # PyBullet is not thread-safe: every twin operation runs on this one thread, in arrival order,
        # while the asyncio loop stays free to answer health queries.
        self._worker = SerialWorker("twin-sim")
        self.observations = ObservationBuffer()
        self.resync_enabled = config.resync_enabled
        self.resyncs = 0  # re-registrations that moved a body
        self.captured = 0  # perception sources' answers to the twin's capture requests

    async def start(self) -> None:
        self.bus.serve(self.key(keys.TWIN_RESET), keys.TWIN_RESET, self.reset)
        self.bus.serve(self.key(keys.TWIN_FILTER), keys.TWIN_FILTER, self.filter)
        self.bus.serve(self.key(keys.TWIN_VALIDATE), keys.TWIN_VALIDATE, self.validate)
        self.bus.serve(self.key(keys.TWIN_SCENE), keys.TWIN_SCENE, self.scene)
        self.bus.serve(self.key(keys.TWIN_ROLLBACK), keys.TWIN_ROLLBACK, self.rollback)
        self.bus.serve(self.key(keys.TWIN_RESYNC), keys.TWIN_RESYNC, self.resync)
        if self.resync_enabled:
            self.bus.subscribe(keys.perception_pattern(self.bus.cell), PerceptionFrame, self._on_frame)

    async def _on_frame(self, _key: str, frame: PerceptionFrame) -> None:
        # Buffered only: frames are read between steps, on the twin's thread, when control asks (``resync``).
        self.observations.add(frame)

    async def stop(self) -> None:
        await self._worker.run(self.twin.close)
        self._worker.shutdown()

    def _publish_state(self, state: Any) -> None:
        self.bus.publish(self.key(keys.TWIN_STATE), keys.TWIN_STATE, state)

    async def reset(self, request: ResetRequest) -> ResetReply:
        reply: ResetReply = await self._worker.run(
            self.twin.reset, request.episode_id, request.task, request.seed
        )
        self._publish_state(reply.state)
        return reply

    async def filter(self, request: FilterRequest) -> FilterReply:
        return await self._worker.run(self.twin.filter, request)

    async def validate(self, request: ValidateRequest) -> ValidateReply:
        reply: ValidateReply = await self._worker.run(self.twin.validate, request)
        if reply.ok:
            self._publish_state(reply.state)
        return reply

    async def rollback(self, request: RollbackRequest) -> RollbackReply:
        reply: RollbackReply = await self._worker.run(self.twin.rollback, request)
        self._publish_state(reply.state)
        return reply

    async def resync(self, request: ResyncRequest) -> ResyncReply:
        """Between steps: gather a window of frames of the world at rest (captured after ``request.after``), then
        re-register."""
        if not self.resync_enabled:
            if not request.gripper_empty:
                raise StateError(
                    "re-registration is off here: set [twin] resync = true (or configure a [[perception]] source)"
                )
            # A missed grasp with nothing observed: the twin answers why it cannot place the body (a halt).
            return await self._worker.run(self.twin.resync, request, {})
        started = time.monotonic()
        window = max(self.config.twin.resync_frames, self.config.twin.resync_window)
        deadline = started + self.config.twin.resync_wait_s
        frames, asked = await self._captured(request, window)
        # A peer that only publishes poses (no capture queryable): wait for its window of fresh frames as before.
        while True:
            heard = [s for s in self.observations.sources() if s not in asked]
            buffered = self.observations.since(request.after, request.episode_id)
            # Every source heard lately has a window of fresh frames of this episode, or says it sees nothing (two
            # empty frames: one could be a capture just before the world's first publication); none heard: no wait.
            if all(
                len(buffered.get(s, [])) >= window or self.observations.idle(s, request.after) >= 2
                for s in heard
            ):
                break
            if time.monotonic() >= deadline:
                break
            await asyncio.sleep(0.005)
        frames.update({s: f for s, f in buffered.items() if s not in asked})
        waited = time.monotonic()
        reply: ResyncReply = await self._worker.run(self.twin.resync, request, frames)
        reply.waited_ms = (waited - started) * 1000
        reply.elapsed_ms = (time.monotonic() - started) * 1000
        if reply.grant is not None:
            self.resyncs += 1
            self._publish_state(reply.state)
        return reply

    async def _captured(
        self, request: ResyncRequest, window: int
    ) -> tuple[dict[str, list[PerceptionFrame]], set[str]]:
        """Ask every perception source for ``window`` frames of the world at rest (``PERCEPTION_CAPTURE``, fanned out):
        the frames of each that answered (captured after ``request.after``, of this episode), and which answered.

        A sim source answers at once with frames of the world state the executor reached, so which frames
        re-registration uses no longer depends on when the periodic captures came; a camera answers with its next
        captures after the world came to rest (its rate bounds that wait)."""
        wait_s = self.config.twin.resync_wait_s
        outcomes = await self.bus.request_all(
            keys.PERCEPTION_CAPTURE.any_instance(self.bus.cell),
            keys.PERCEPTION_CAPTURE,
            CaptureRequest(
                episode_id=request.episode_id,
                after=request.after,
                world_seq=request.world_seq,
                frames=window,
                wait_s=wait_s,
            ),
            timeout=wait_s + CAPTURE_SLACK_S,
        )
        frames: dict[str, list[PerceptionFrame]] = {}
        asked: set[str] = set()
        for outcome in outcomes:
            reply = outcome.value
            if outcome.error is not None or not isinstance(reply, CaptureReply):
                continue  # a source that failed or did not answer in time: nothing from it this time
            asked.add(reply.source)
            self.captured += 1
            # Never a frame from before the world came to rest (a sim source stamps its frames no earlier than it).
            kept = [
                f for f in reply.frames if f.episode_id == request.episode_id and f.stamp >= request.after
            ]
            if kept:
                frames[reply.source] = kept
        return frames, asked

    async def scene(self, _: SceneRequest) -> SceneReply:
        def current() -> SceneReply:
            if self.twin.world is None:
                return SceneReply(scene=None, state=None)
            return SceneReply(scene=self.twin.scene, state=self.twin.snapshot())

        return await self._worker.run(current)

    def health_detail(self) -> dict[str, str | int | float | bool | None]:
        return {
            "episode": self.twin.episode_id or None,
            "version": self.twin.version,
            "resync": self.resync_enabled,
            "resyncs": self.resyncs,
            "captured": self.captured,
            "perception_sources": ",".join(self.observations.sources()) or None,
        }
