"""The executor as a Zenoh service: ``begin``, ``execute`` and ``abort``.

It never trusts a peer because it can publish on a key: a segment moves the robot only when its token verifies
against the secret shared with the twin, continues the executor's own version chain (``from_version`` equals the
version it last reached, so a replayed or out-of-order token is refused), carries an unused nonce, lies inside the
workspace box and within the motion limits. After each segment the executed TCP (and, in the simulated world, every
object) is compared with the twin's committed prediction; past the thresholds the episode is halted.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque

import numpy as np

from services.config import ProjectConfig
from services.executor.backends import Observation, RobotBackend, make_backend
from shared import keys, tokens
from shared.bus import Bus
from shared.errors import SafetyError, TokenError
from shared.messages import (
    AbortReply,
    AbortRequest,
    BeginReply,
    BeginRequest,
    Divergence,
    ExecuteReply,
    ExecuteRequest,
    TwinState,
    ValidatedSegment,
)
from shared.service import SerialWorker, Service
from shared.sim.world import scene_id

log = logging.getLogger("ag.executor")


class ExecutorService(Service):
    name = "executor"

    def __init__(self, bus: Bus, instance: str, config: ProjectConfig) -> None:
        super().__init__(bus, instance)
        self.config = config.executor
        self.security = config.security
        self._secret = tokens.load_secret(config.security)
        self.backend: RobotBackend | None = None
        self.episode_id: str | None = None
        self.version: int | None = None
        self.halted: str | None = None
        self.executed = 0
        self._nonces: deque[str] = deque(maxlen=4096)
        self._motion = asyncio.Lock()
        self._worker = SerialWorker("executor-robot")

    async def start(self) -> None:
        self.bus.serve(self.key(keys.EXEC_BEGIN), keys.EXEC_BEGIN, self.begin)
        self.bus.serve(self.key(keys.EXEC_EXECUTE), keys.EXEC_EXECUTE, self.execute)
        self.bus.serve(self.key(keys.EXEC_ABORT), keys.EXEC_ABORT, self.abort)

    async def stop(self) -> None:
        if self.backend is not None:
            await self._worker.run(self.backend.stop)
            await self._worker.run(self.backend.close)
        self._worker.shutdown()

    # ------------------------------------------------------------------------------------------ checking
    def _verify(self, grant: ValidatedSegment, kind: str) -> None:
        try:
            if grant.kind != kind:
                raise TokenError(f"a {grant.kind!r} grant cannot be used to {kind}")
            if grant.cell != self.cell:
                raise TokenError(f"the grant is for cell {grant.cell!r}, this executor serves {self.cell!r}")
            tokens.verify(grant, self._secret, self.security.token_ttl_s)
            if grant.nonce in self._nonces:
                raise TokenError(f"the grant {grant.nonce} was already used (replay)")
        except TokenError as exc:
            log.warning("refused a grant for episode %s: %s", grant.episode_id, exc.message)
            raise

    def _check_motion(self, grant: ValidatedSegment) -> None:
        segment = grant.segment
        if segment is None:
            raise SafetyError("a segment grant without a segment")
        lo, hi = np.array(self.config.workspace.min), np.array(self.config.workspace.max)
        outside = np.where(np.any((segment.waypoints < lo) | (segment.waypoints > hi), axis=1))[0]
        if len(outside):
            point = segment.waypoints[outside[0]]
            raise SafetyError(
                f"waypoint {int(outside[0])} {np.round(point, 3).tolist()} is outside the workspace box"
            )
        gaps = np.linalg.norm(np.diff(segment.waypoints, axis=0), axis=1)
        if len(gaps) and float(gaps.max()) > self.config.max_waypoint_gap:
            raise SafetyError(
                f"waypoints {float(gaps.max()) * 1000:.0f} mm apart exceed {self.config.max_waypoint_gap * 1000:.0f} mm"
            )
        if float(gaps.sum()) > self.config.max_segment_length:
            raise SafetyError(
                f"segment of {float(gaps.sum()):.3f} m exceeds {self.config.max_segment_length} m"
            )

    # ------------------------------------------------------------------------------------------ serving
    async def begin(self, request: BeginRequest) -> BeginReply:
        grant = request.grant
        self._verify(grant, "reset")
        if scene_id(request.scene) != grant.scene_id:
            raise TokenError("the scene sent does not match the scene the twin granted")
        backend_name = request.backend or self.config.backend
        if backend_name not in self.config.backends:
            raise SafetyError(
                f"backend {backend_name!r} is not enabled here (enabled: {self.config.backends})"
            )
        async with self._motion:
            self._nonces.append(grant.nonce)
            if self.backend is not None:
                await self._worker.run(self.backend.stop)
                await self._worker.run(self.backend.close)
            backend = make_backend(backend_name, self.config.sim, self.config.max_tool_speed)
            observation: Observation = await self._worker.run(backend.begin, request.scene)
            self.backend = backend
            self.episode_id = grant.episode_id
            self.version = grant.to_version
            self.halted = None
        log.info("episode %s begins on backend %s at v%d", grant.episode_id, backend_name, grant.to_version)
        return BeginReply(backend=backend_name, tcp=observation.tcp)

    async def execute(self, request: ExecuteRequest) -> ExecuteReply:
        started = time.perf_counter()
        grant = request.validated
        self._verify(grant, "segment")
        if tokens.state_digest(request.predicted) != grant.state_digest:
            raise TokenError("the predicted state sent is not the state the twin committed with this grant")
        async with self._motion:
            if self.backend is None or self.episode_id is None:
                raise SafetyError("no episode has begun on this executor")
            if self.halted:
                raise SafetyError(f"episode {self.episode_id} is halted: {self.halted}")
            if grant.episode_id != self.episode_id:
                raise TokenError(
                    f"the grant is for episode {grant.episode_id}, the executor runs {self.episode_id}"
                )
            if grant.from_version != self.version:
                raise TokenError(
                    f"the grant starts at v{grant.from_version}, the robot is at v{self.version} (stale or replayed)"
                )
            self._check_motion(grant)
            self._nonces.append(grant.nonce)
            assert grant.segment is not None
            try:
                observation: Observation = await self._worker.run(
                    self.backend.execute, grant.segment, grant.gripper
                )
            except SafetyError as exc:
                self.halted = exc.message
                raise
            self.version = grant.to_version
            self.executed += 1
            divergence = self._divergence(observation, request.predicted)
            outcome = await self._worker.run(self.backend.success)
        reason = ""
        ok = True
        if (
            divergence.tcp_m > self.config.divergence_tcp
            or divergence.objects_m > self.config.divergence_objects
        ):
            ok = False
            reason = (
                f"divergence from the twin: TCP {divergence.tcp_m * 1000:.0f} mm, "
                f"{divergence.worst_object or 'objects'} {divergence.objects_m * 1000:.0f} mm"
            )
            self.halted = reason
            log.warning("episode %s halted: %s", self.episode_id, reason)
        return ExecuteReply(
            ok=ok,
            reason=reason,
            backend=self.backend.name,
            tcp=observation.tcp,
            divergence=divergence,
            task_success=None if outcome is None else outcome[0],
            task_detail="" if outcome is None else outcome[1],
            elapsed_ms=(time.perf_counter() - started) * 1000,
        )

    @staticmethod
    def _divergence(observation: Observation, predicted: TwinState) -> Divergence:
        tcp = float(np.linalg.norm(np.array(observation.tcp.position) - np.array(predicted.tcp.position)))
        worst, worst_name = 0.0, None
        if observation.bodies is not None:
            actual = {b.name: np.array(b.position) for b in observation.bodies}
            for body in predicted.bodies:
                if body.name in actual:
                    error = float(np.linalg.norm(actual[body.name] - np.array(body.position)))
                    if error > worst:
                        worst, worst_name = error, body.name
        return Divergence(tcp_m=tcp, objects_m=worst, worst_object=worst_name)

    async def abort(self, request: AbortRequest) -> AbortReply:
        if self.episode_id is not None and request.episode_id not in (self.episode_id, "*"):
            return AbortReply(stopped=False, detail=f"the executor runs episode {self.episode_id}")
        self.halted = f"aborted: {request.reason}"
        if self.backend is not None:
            # Not behind the motion lock: a stop must reach the robot while a segment is running.
            self.backend.stop()
        log.warning("episode %s aborted: %s", self.episode_id, request.reason)
        return AbortReply(stopped=True, detail=self.halted)

    def health_detail(self) -> dict[str, str | int | float | bool | None]:
        return {
            "backend": None if self.backend is None else self.backend.name,
            "episode": self.episode_id,
            "version": self.version,
            "halted": self.halted,
            "executed": self.executed,
        }
