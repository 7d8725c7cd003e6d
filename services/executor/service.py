"""The executor as a Zenoh service: ``begin``, ``execute`` and ``abort``.

It never trusts a peer because it can publish on a key: a segment moves the robot only when its token verifies
against the secret shared with the twin, continues the executor's own version chain (``from_version`` equals the
version it last reached, so a replayed or out-of-order token is refused), carries an unused nonce, lies inside the
workspace box and within the displacement limits, starts where the robot is, and, once timed for the robot (one
sample per control period, ``motion.plan``), stays within the tool speed, acceleration, angular speed and joint
speed limits. These checks sit in front of every backend. After each segment the executed TCP (the sim world's, or
the robot's ``getActualTCPPose``) and, in the simulated world, every object are compared with the twin's committed
prediction; past the thresholds the episode is halted.

Abort: from the REST API (control sends ``abort``), or when the control instance that was alive when the episode
began loses its liveliness token (control died, or its host vanished from the network): the backend stops the robot
at once (a running segment ends early) and the episode is halted until the next begin.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque

import numpy as np

from services.executor import motion
from services.executor.backends import Observation, RobotBackend
from services.executor.registry import make_backend
from shared import keys, tokens
from shared.bus import Bus
from shared.errors import MotionRefused, SafetyError, StopFailed, TokenError
from shared.geometry import quat_angle
from shared.messages import (
    AbortReply,
    AbortRequest,
    BeginReply,
    BeginRequest,
    Divergence,
    ExecuteReply,
    ExecuteRequest,
    ExecutorResetReply,
    ExecutorResetRequest,
    Segment,
    SegmentTiming,
    SyncReply,
    SyncRequest,
    TwinState,
    ValidatedSegment,
    WorldState,
)
from shared.service import SerialWorker, Service
from shared.settings.project import ProjectConfig
from shared.sim.bodies import scene_id

log = logging.getLogger("ag.executor")


class ExecutorService(Service):
    name = "executor"

    def __init__(self, bus: Bus, instance: str, config: ProjectConfig) -> None:
        super().__init__(bus, instance)
        self.config = config.executor
        self.security = config.security
        self._secret = tokens.load_secret(config.security)
        self.limits = motion.MotionLimits(
            tool_speed=self.config.max_tool_speed,
            tool_acceleration=self.config.max_tool_acceleration,
            tool_angular_speed=self.config.max_tool_angular_speed,
            joint_speed=self.config.max_joint_speed,
        )
        self.backend: RobotBackend | None = None
        self._backends: dict[str, RobotBackend] = {}  # kept across episodes (a robot connection is expensive)
        self.episode_id: str | None = None
        self.version: int | None = None
        self.halted: str | None = None
        # A stop that could not be delivered: the link to the robot was cut, and no episode begins until a person
        # has checked the robot and reset the executor (``reset``).
        self.faulted: str | None = None
        self._stop_watch: asyncio.Task[None] | None = None
        self._motion_ended = asyncio.Event()  # set whenever no segment is running
        self._motion_ended.set()
        self.executed = 0
        self.moving = False  # a segment is being executed by the backend right now
        self.last: Observation | None = None
        self.last_divergence: Divergence | None = None
        self._nonces: deque[str] = deque(maxlen=4096)
        self._motion = asyncio.Lock()
        self._worker = SerialWorker("executor-robot")
        self._controllers_alive: set[str] = set()
        self._controllers: set[str] = set()  # control instances the running episode depends on
        # The WorldState counter, per episode (a process-wide one would make a seeded episode's world states, and
        # so the sim perception source's seeded errors, depend on how many episodes this executor ran before it),
        # and the seq of the last one published at rest: what a reply names as the world state reached.
        self._world_seq = 0
        self.world_seq: int | None = None
        # With re-registration on, an object's divergence is the twin's to correct between steps, up to its safety
        # bound: the monitor halts on objects only past that bound (the TCP's divergence still halts as before).
        self.objects_limit = (
            max(self.config.divergence_objects, config.twin.resync_max_correction)
            if config.resync_enabled
            else self.config.divergence_objects
        )
        # ... and a body the robot touched during the segment (knocked over by it) past that bound is the twin's to
        # take where it is seen (``[twin] resync_take_tipped``, issue 30 §3): it does not halt the monitor.
        self.exempt_touched = config.resync_enabled and config.twin.resync_take_tipped

    async def start(self) -> None:
        self.bus.serve(self.key(keys.EXEC_BEGIN), keys.EXEC_BEGIN, self.begin)
        self.bus.serve(self.key(keys.EXEC_EXECUTE), keys.EXEC_EXECUTE, self.execute)
        self.bus.serve(self.key(keys.EXEC_ABORT), keys.EXEC_ABORT, self.abort)
        self.bus.serve(self.key(keys.EXEC_RESET), keys.EXEC_RESET, self.reset)
        self.bus.serve(self.key(keys.EXEC_SYNC), keys.EXEC_SYNC, self.sync)
        self.bus.watch_alive("control", self._on_control)

    async def stop(self) -> None:
        self._stop_all("the executor is shutting down")
        for backend in self._backends.values():
            await self._worker.run(backend.close)
        self._worker.shutdown()

    # ------------------------------------------------------------------------------------------ liveliness
    def _on_control(self, service: str, instance: str, alive: bool) -> None:
        if alive:
            self._controllers_alive.add(instance)
            return
        self._controllers_alive.discard(instance)
        if instance in self._controllers and self.episode_id is not None and not self.halted:
            self._halt(
                f"aborted: the controlling service control/{instance} disappeared (liveliness token gone)"
            )

    def _halt(self, reason: str) -> None:
        """Stop the robot now and refuse every later segment of this episode."""
        self.halted = reason
        log.warning("episode %s halted: %s", self.episode_id, reason)
        self._stop_all(reason)
        if self.moving and self._stop_watch is None:
            self._stop_watch = asyncio.get_running_loop().create_task(self._watch_stop(reason))

    def _stop_all(self, reason: str) -> None:
        """A stop to every backend (not behind the motion lock: it must reach a robot that is moving)."""
        for backend in self._backends.values():
            try:
                backend.stop()
            except StopFailed as exc:
                self._fault(backend, f"{reason}: {exc.message}")

    async def _watch_stop(self, reason: str) -> None:
        """A stopped segment ends within a period and the deceleration; one still running was not stopped."""
        try:
            await asyncio.wait_for(self._motion_ended.wait(), self.config.stop_timeout_s)
        except TimeoutError:
            if self.moving and self.backend is not None:
                self._fault(
                    self.backend,
                    f"{reason}: the segment was still running {self.config.stop_timeout_s:g} s after the stop",
                )
        finally:
            self._stop_watch = None

    def _fault(self, backend: RobotBackend, reason: str) -> None:
        """The stop did not take: cut the link to the robot (its controller's watchdog stops the arm), refuse motion."""
        backend.kill()
        self.faulted = self.faulted or reason
        self.halted = self.halted or reason
        log.error(
            "FAULT on backend %s: %s. The link to the robot was cut; check the robot, then reset the executor "
            "(POST /executor/reset)",
            backend.name,
            reason,
        )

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

    def _check_motion(self, grant: ValidatedSegment) -> Segment:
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
        rotation = math.degrees(quat_angle(segment.orientations[0], segment.orientations[-1]))
        if rotation > self.config.max_segment_rotation_deg:
            raise SafetyError(
                f"segment turns the tool {rotation:.0f} deg, over executor.max_segment_rotation_deg = "
                f"{self.config.max_segment_rotation_deg:.0f}"
            )
        return segment

    def _plan(self, backend: RobotBackend, segment: Segment) -> tuple[motion.Trajectory, dict[str, float]]:
        """Time the segment for this backend and check the timing, the start and the joints (runs on the worker)."""
        if self.last is not None:
            offset = float(np.linalg.norm(np.array(self.last.tcp.position) - segment.waypoints[0]))
            if offset > self.config.max_start_offset:
                raise SafetyError(
                    f"the segment starts {offset * 1000:.0f} mm from the robot's TCP, over "
                    f"executor.max_start_offset = {self.config.max_start_offset * 1000:.0f} mm"
                )
        return motion.plan_within_limits(
            segment.waypoints,
            segment.orientations,
            self.limits,
            backend.period,
            backend.kinematics(),
            None if self.last is None else self.last.joints,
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
        self._refuse_if_faulted()
        async with self._motion:
            self._nonces.append(grant.nonce)
            if self.backend is not None:
                try:
                    await self._worker.run(self.backend.stop)
                except StopFailed as exc:
                    self._fault(self.backend, exc.message)
                    self._refuse_if_faulted()
                if self.backend.name != backend_name:
                    await self._worker.run(self.backend.close)
                    self._backends.pop(self.backend.name, None)
            self.backend = None
            self.episode_id = None
            backend = self._backends.get(backend_name)
            if backend is None:
                backend = make_backend(backend_name, self.config, self.security.token_secret_env)
                self._backends[backend_name] = backend
            observation: Observation = await self._worker.run(backend.begin, request.scene)
            self.backend = backend
            self.episode_id = grant.episode_id
            self.version = grant.to_version
            self.halted = None
            self.last = observation
            self.last_divergence = None
            self._controllers = set(self._controllers_alive)
            self._world_seq = 0
            self.world_seq = self._publish_world(backend, observation)
        log.info(
            "episode %s begins on backend %s at v%d (controlled by %s)",
            grant.episode_id,
            backend_name,
            grant.to_version,
            ", ".join(f"control/{c}" for c in sorted(self._controllers)) or "no control service",
        )
        return BeginReply(backend=backend_name, tcp=observation.tcp, world_seq=self.world_seq)

    async def execute(self, request: ExecuteRequest) -> ExecuteReply:
        started = time.perf_counter()
        grant = request.validated
        self._verify(grant, "segment")
        if tokens.state_digest(request.predicted) != grant.state_digest:
            raise TokenError("the predicted state sent is not the state the twin committed with this grant")
        self._refuse_if_faulted()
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
            backend = self.backend
            try:
                segment = self._check_motion(grant)
                trajectory, peaks = await self._worker.run(self._plan, backend, segment)
            except (
                SafetyError
            ) as exc:  # refused before anything moved: the episode may go on from where it is
                log.warning("episode %s: refused a segment: %s", self.episode_id, exc.message)
                raise MotionRefused(exc.message) from None
            self._nonces.append(grant.nonce)
            if self.halted:  # an abort arrived while the segment was being checked
                raise SafetyError(f"episode {self.episode_id} is halted: {self.halted}")
            self.moving = True
            self._motion_ended.clear()
            if self.last is not None:
                self._publish_world(backend, self.last, moving=True)
            try:
                observation: Observation = await self._worker.run(
                    backend.execute, segment, grant.gripper, trajectory
                )
            except MotionRefused:
                raise  # the robot's own checks refused it before it moved: not a halt
            except SafetyError as exc:
                self.halted = self.halted or exc.message
                raise
            finally:
                self.moving = False
                self._motion_ended.set()
            start_joints = None if self.last is None else self.last.joints
            self.last = observation
            self.world_seq = self._publish_world(backend, observation)
            exempt = set(observation.touched) if self.exempt_touched else set()
            divergence = divergence_from(observation, request.predicted, exempt)
            self.last_divergence = divergence
            if observation.aborted:
                # The robot stopped somewhere inside the segment: the twin's state no longer holds.
                self.halted = self.halted or observation.aborted
                log.warning("episode %s: %s", self.episode_id, observation.aborted)
                return self._reply(
                    backend, False, observation.aborted, observation, divergence, None, started
                )
            self.version = grant.to_version
            self.executed += 1
            outcome = await self._worker.run(backend.success)
        # The segment ran to its end on this time law: what an export samples its frames along.
        timing = SegmentTiming(
            dt=trajectory.dt,
            progress=[round(float(x), 9) for x in trajectory.progress],
            joints=None if start_joints is None else [float(x) for x in start_joints],
        )
        missed = grant.gripper == "close" and self._missed_grasp(observation, request.predicted)
        retry = missed and self.config.missed_grasp == "retry"
        reason = self._diverged(divergence, observation, request.predicted, ignore_missed_grasp=retry)
        if retry and not reason:
            # Not a fault of the robot: the object was not where the twin believed (it moved, or the grasp was
            # marginal). The robot is where the twin predicted; control has the twin let go and plan again.
            log.warning(
                "episode %s: the grasp of %s missed (closed on nothing); the episode goes on",
                self.episode_id,
                request.predicted.attached,
            )
            missed_reason = "the grasp missed: " + self._closed_on_nothing(request.predicted)
            reply = self._reply(backend, False, missed_reason, observation, divergence, outcome, started)
            reply.missed_grasp, reply.timing = True, timing
            return reply
        if reason:
            self.halted = reason
            log.warning("episode %s halted: %s", self.episode_id, reason)
        else:
            log.debug(
                "episode %s v%d: %s, peaks %s",
                self.episode_id,
                self.version,
                observation.detail,
                {k: round(v, 3) for k, v in peaks.items()},
            )
        reply = self._reply(backend, not reason, reason, observation, divergence, outcome, started)
        reply.timing = timing
        return reply

    def _reply(
        self,
        backend: RobotBackend,
        ok: bool,
        reason: str,
        observation: Observation,
        divergence: Divergence,
        outcome: tuple[bool, str] | None,
        started: float,
    ) -> ExecuteReply:
        return ExecuteReply(
            ok=ok,
            reason=reason,
            backend=backend.name,
            tcp=observation.tcp,
            divergence=divergence,
            task_success=None if outcome is None else outcome[0],
            task_detail="" if outcome is None else outcome[1],
            elapsed_ms=(time.perf_counter() - started) * 1000,
            world_seq=self.world_seq,
            joints=None if observation.joints is None else [float(x) for x in observation.joints],
            touched=observation.touched,
        )

    @staticmethod
    def _missed_grasp(observation: Observation, predicted: TwinState) -> bool:
        """The twin validated a grasp (it predicts a held body) and the jaw closed on nothing."""
        return observation.holding is False and predicted.attached is not None

    @staticmethod
    def _closed_on_nothing(predicted: TwinState) -> str:
        return f"the twin expects the gripper to hold {predicted.attached}, it closed on nothing"

    def _diverged(
        self,
        divergence: Divergence,
        observation: Observation,
        predicted: TwinState,
        ignore_missed_grasp: bool = False,
    ) -> str:
        """Why the world no longer matches the twin's committed prediction, or "" (``ignore_missed_grasp``: the
        jaw closed on nothing and ``[executor] missed_grasp = "retry"``: that is not counted)."""
        reasons = []
        if divergence.tcp_m > self.config.divergence_tcp or divergence.objects_m > self.objects_limit:
            reasons.append(
                f"TCP {divergence.tcp_m * 1000:.0f} mm, "
                f"{divergence.worst_object or 'objects'} {divergence.objects_m * 1000:.0f} mm"
            )
        if math.degrees(divergence.tcp_rad) > self.config.divergence_tcp_deg:
            reasons.append(f"TCP orientation {math.degrees(divergence.tcp_rad):.1f} deg")
        if (
            observation.holding is not None
            and observation.holding != (predicted.attached is not None)
            and not ignore_missed_grasp
        ):
            reasons.append(
                self._closed_on_nothing(predicted)
                if predicted.attached is not None
                else "the gripper holds something the twin does not expect"
            )
        return ("divergence from the twin: " + "; ".join(reasons)) if reasons else ""

    def _publish_world(
        self, backend: RobotBackend, observation: Observation, moving: bool = False
    ) -> int | None:
        """The simulated world's truth, for the ``sim`` perception source (nothing for a robot or a dry run); the
        seq it was published under (None: nothing published)."""
        scene = backend.world_scene()
        if scene is None or observation.bodies is None or self.episode_id is None:
            return None
        self._world_seq += 1
        self.bus.publish(
            self.key(keys.EXEC_WORLD),
            keys.EXEC_WORLD,
            WorldState(
                episode_id=self.episode_id,
                seq=self._world_seq,
                stamp=time.time(),
                moving=moving,
                scene=scene,
                joints=[] if observation.joints is None else [float(q) for q in observation.joints],
                tcp=observation.tcp,
                attached=observation.attached,
                bodies=observation.bodies,
                particles=[]
                if observation.particles is None
                else [tuple(float(v) for v in p) for p in observation.particles],
            ),
        )
        return self._world_seq

    async def sync(self, request: SyncRequest) -> SyncReply:
        """The twin re-registered bodies between steps: move the version chain on (old grants are void)."""
        grant = request.grant
        self._verify(grant, "resync")
        if tokens.state_digest(request.state) != grant.state_digest:
            raise TokenError("the state sent is not the state the twin committed with this resync grant")
        async with self._motion:
            if self.episode_id is None:
                raise SafetyError("no episode has begun on this executor")
            if grant.episode_id != self.episode_id:
                raise TokenError(
                    f"the grant is for episode {grant.episode_id}, the executor runs {self.episode_id}"
                )
            if grant.from_version != self.version:
                raise TokenError(
                    f"the resync starts at v{grant.from_version}, the robot is at v{self.version} (stale or replayed)"
                )
            self._nonces.append(grant.nonce)
            self.version = grant.to_version
        log.info("episode %s: the twin re-registered, now at v%d", self.episode_id, self.version)
        return SyncReply(version=self.version)

    def _refuse_if_faulted(self) -> None:
        if self.faulted:
            raise SafetyError(
                f"the executor is faulted ({self.faulted}): a person checks the robot, then resets the executor "
                "(POST /executor/reset)"
            )

    async def abort(self, request: AbortRequest) -> AbortReply:
        if self.episode_id is not None and request.episode_id not in (self.episode_id, "*"):
            return AbortReply(stopped=False, detail=f"the executor runs episode {self.episode_id}")
        self._halt(f"aborted: {request.reason}")
        if self._stop_watch is not None:  # a segment is stopping: report whether it did
            await asyncio.shield(self._stop_watch)
        return AbortReply(stopped=self.faulted is None, detail=self.halted or "", faulted=self.faulted)

    async def reset(self, request: ExecutorResetRequest) -> ExecutorResetReply:
        """A person cleared a fault after checking the robot; the next episode connects afresh."""
        cleared = self.faulted
        if cleared is not None:
            async with self._motion:
                for backend in self._backends.values():
                    await self._worker.run(backend.close)
                self._backends.clear()
                self.backend = None
                self.episode_id = None
                self.faulted = None
            log.warning("fault cleared by %s (%s): %s", request.operator, request.note or "no note", cleared)
        return ExecutorResetReply(cleared=cleared)

    def health_detail(self) -> dict[str, str | int | float | bool | None]:
        detail: dict[str, str | int | float | bool | None] = {
            "backend": None if self.backend is None else self.backend.name,
            "episode": self.episode_id,
            "version": self.version,
            "halted": self.halted,
            "faulted": self.faulted,
            "executed": self.executed,
            "moving": self.moving,
            "divergence_tcp_m": None
            if self.last_divergence is None
            else round(self.last_divergence.tcp_m, 4),
            "controllers": ",".join(sorted(self._controllers)) or None,
        }
        if self.backend is not None:
            detail.update(self.backend.health())
        return detail


def divergence_from(observation: Observation, predicted: TwinState, exempt: set[str]) -> Divergence:
    """How far the world is from the twin's prediction: the TCP, and the worst body not in ``exempt`` (with
    re-registration on, the bodies the robot touched during the segment: the twin takes them where they are seen)."""
    tcp = float(np.linalg.norm(np.array(observation.tcp.position) - np.array(predicted.tcp.position)))
    turn = quat_angle(observation.tcp.orientation, predicted.tcp.orientation)
    worst, worst_name = 0.0, None
    if observation.bodies is not None:
        actual = {b.name: np.array(b.position) for b in observation.bodies}
        for body in predicted.bodies:
            if body.name in actual and body.name not in exempt:
                error = float(np.linalg.norm(actual[body.name] - np.array(body.position)))
                if error > worst:
                    worst, worst_name = error, body.name
    return Divergence(tcp_m=tcp, tcp_rad=turn, objects_m=worst, worst_object=worst_name)
