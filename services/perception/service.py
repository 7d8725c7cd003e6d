"""A perception source as a Zenoh service: captures at its rate, publishes ``ag/<cell>/perception/<name>/poses``.

``sim`` follows the executor's world publications (``ag/<cell>/executor/<instance>/world``) and publishes noisy, partial,
delayed observations of them; ``aruco`` reads camera frames (``cv2.VideoCapture``) and follows the twin's scene
(``ag/<cell>/twin/*/state``, the scene queried from the twin on a new one) for the markers to look for. PyBullet
and OpenCV work runs on one worker thread; the asyncio loop only schedules captures and publications.

Both also serve ``ag/<cell>/perception/<name>/capture``: the twin's re-registration asks for frames of the world at
rest. The sim source answers with frames of exactly the world state the executor reached (``world_seq``), made on
request, so re-registration neither waits for the next periodic capture nor depends on which captures came when. A
camera cannot see the future: the aruco source answers with its next captures after the world came to rest, so
there the wait stays, bounded by the camera's rate (``frames / rate_hz``, at most ``wait_s``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import Callable

from services.perception.aruco import ArucoSource
from services.perception.simsource import SimSource
from shared import keys
from shared.bus import Bus
from shared.errors import AGError, ConfigError
from shared.messages import (
    CaptureReply,
    CaptureRequest,
    PerceptionFrame,
    SceneSpec,
    TwinState,
    WorldState,
)
from shared.mirror import StateFollower
from shared.service import SerialWorker, Service
from shared.settings.perception import PerceptionConfig
from shared.settings.project import ProjectConfig

log = logging.getLogger("ag.perception")


class PerceptionService(Service):
    name = "perception"

    def __init__(self, bus: Bus, instance: str, config: ProjectConfig) -> None:
        super().__init__(bus, instance)
        entry = next((p for p in config.perception if p.name == instance), None)
        if entry is None:
            raise ConfigError(
                f"no [[perception]] entry named {instance!r} (configured: {[p.name for p in config.perception]})"
            )
        self.entry: PerceptionConfig = entry
        self.executor_instance = config.executor.instance
        self._worker = SerialWorker(f"perception-{instance}")
        self.sim = SimSource(entry) if entry.source == "sim" else None
        self.aruco = ArucoSource(entry) if entry.source == "aruco" else None
        self._follower: StateFollower | None = None
        self._loop_task: asyncio.Task[None] | None = None
        self.published = 0
        self.captures = 0  # capture requests answered (re-registrations that asked this source)
        self.last_error = ""
        # Woken on every new world publication (sim) or captured frame (aruco): what a capture request waits for.
        self._news = asyncio.Event()
        self._recent: deque[PerceptionFrame] = deque(maxlen=64)  # aruco: the latest captured frames

    async def start(self) -> None:
        self.bus.serve(self.key(keys.PERCEPTION_CAPTURE), keys.PERCEPTION_CAPTURE, self.capture)
        if self.sim is not None:
            self.bus.subscribe(
                keys.EXEC_WORLD.key(self.cell, self.executor_instance), WorldState, self._on_world
            )
        else:
            self._follower = StateFollower(
                self.bus, wait_s=0.0, timeout_s=5.0, on_scene=self._on_scene, on_state=self._on_state
            )
            self._follower.start()
        self._loop_task = asyncio.get_running_loop().create_task(self._run())

    async def stop(self) -> None:
        if self._loop_task is not None:
            self._loop_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._loop_task
        source = self.sim or self.aruco
        if source is not None:
            await self._worker.run(source.close)
        self._worker.shutdown()

    async def _on_world(self, _key: str, truth: WorldState) -> None:
        if self.sim is not None:
            self.sim.update(truth)
            self._wake()

    def _wake(self) -> None:
        news, self._news = self._news, asyncio.Event()
        news.set()

    async def _until(self, ready: Callable[[], bool], deadline: float) -> bool:
        """Wait (on the loop, woken by news) until ``ready()`` or the monotonic ``deadline``; whether it is ready."""
        while not ready():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._news.wait(), remaining)
        return True

    async def capture(self, request: CaptureRequest) -> CaptureReply:
        """Frames of the world at rest for a re-registration (``CaptureRequest``), within ``request.wait_s``."""
        started = time.monotonic()
        deadline = started + request.wait_s
        name = self.entry.name
        self.captures += 1
        if self.sim is not None:
            sim = self.sim

            def reached() -> bool:
                # The state the executor replied with is published before the reply: only its delivery is awaited.
                truth = sim.truth
                return (
                    truth is not None
                    and truth.episode_id == request.episode_id
                    and (request.world_seq is None or truth.seq >= request.world_seq)
                    and not truth.moving
                )

            if request.world_seq is None and not reached():
                # No simulated world named (a robot or a dry run) and none of this episode seen: nothing to look at.
                return CaptureReply(source=name, idle=True, detail="no simulated world of this episode")
            if not await self._until(reached, deadline):
                detail = f"world state {request.world_seq} of episode {request.episode_id} not received"
                log.warning("capture: %s within %.1f s", detail, request.wait_s)
                return CaptureReply(source=name, waited_ms=(time.monotonic() - started) * 1000, detail=detail)
            truth = sim.truth
            assert truth is not None  # reached() held
            # Stamped now, after the world came to rest: a frame never predates the motion it follows.
            stamp = max(time.time(), request.after)
            frames = await self._worker.run(sim.frames, truth, request.frames, stamp)
            return CaptureReply(source=name, frames=frames, waited_ms=(time.monotonic() - started) * 1000)

        def fresh() -> list[PerceptionFrame]:
            return [f for f in self._recent if f.episode_id == request.episode_id and f.stamp > request.after]

        # A camera: its next captures after the world came to rest (the wait is the camera's, ~frames / rate_hz).
        await self._until(lambda: len(fresh()) >= request.frames, deadline)
        frames = fresh()[-request.frames :]
        return CaptureReply(
            source=name,
            frames=frames,
            waited_ms=(time.monotonic() - started) * 1000,
            detail=""
            if len(frames) >= request.frames
            else f"{len(frames)} of {request.frames} frames in time",
        )

    async def _on_scene(self, scene: SceneSpec) -> None:
        if self.aruco is not None:
            await self._worker.run(self.aruco.set_scene, scene, self.aruco.episode_id)

    async def _on_state(self, state: TwinState) -> None:
        if self.aruco is not None:
            self.aruco.episode_id = state.episode_id

    def _capture(self) -> PerceptionFrame | None:
        """One capture on the worker thread: the sim's view of the world, or one frame of every camera."""
        stamp = time.time()
        if self.sim is not None:
            return self.sim.capture(stamp)
        if self.aruco is None or not self.aruco.markers:
            if self.aruco is not None:
                self.aruco.read()  # keep the camera's buffer fresh while no scene is known
            return None
        images = self.aruco.read()
        if images is None:
            return None
        return self.aruco.observe(images, time.time())

    async def _run(self) -> None:
        period = 1.0 / self.entry.rate_hz
        latency = self.entry.latency_s if self.sim is not None else 0.0
        loop = asyncio.get_running_loop()
        next_at = loop.time()
        while True:
            try:
                frame = await self._worker.run(self._capture)
            except AGError as exc:
                # A camera that cannot be opened or a bad frame: said in health and the log, the service goes on.
                if exc.message != self.last_error:
                    log.error("%s", exc.message)
                self.last_error = exc.message
                frame = None
            if frame is not None:
                if self.aruco is not None and frame.episode_id:
                    self._recent.append(frame)
                    self._wake()
                loop.call_later(latency, self._publish, frame)
            next_at += period
            delay = next_at - loop.time()
            if delay < 0:
                next_at = loop.time()  # fell behind (a slow frame): no burst to catch up
            await asyncio.sleep(max(0.0, delay))

    def _publish(self, frame: PerceptionFrame) -> None:
        if self.bus.closed:
            return
        self.bus.publish(self.key(keys.PERCEPTION_POSES), keys.PERCEPTION_POSES, frame)
        self.published += 1

    def health_detail(self) -> dict[str, str | int | float | bool | None]:
        detail: dict[str, str | int | float | bool | None] = {
            "source": self.entry.source,
            "rate_hz": self.entry.rate_hz,
            "published": self.published,
            "captures": self.captures,
            "error": self.last_error or None,
        }
        if self.sim is not None:
            detail["hidden"] = ",".join(self.sim.hidden) or None
        if self.aruco is not None:
            detail["markers"] = len(self.aruco.markers)
            detail["cameras"] = len(self.aruco.cameras)
        return detail
