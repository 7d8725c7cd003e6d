"""A ``policy:<name>`` episode: an external VLA policy drives the robot through AntiGrounding's safety path.

Per query: render the configured views of the twin's committed state (no candidates drawn), build the observation
the server expects (images, state, the instruction), ask for a chunk of actions. Per action, one step: the action
becomes a TCP target (position and orientation: an EE delta in the robot base frame, or joint positions / velocities
through the UR5e's forward kinematics) and a gripper command; the twin filters it as a whole segment, the validation
gate runs it with physics, and the executor executes exactly the validated waypoints under the twin's grant. A
policy can never move the robot around that path.

What the filter, the gate or the executor refuses is the policy's failure: the step records the reason and nothing
moves (a refused execution puts the twin back). A segment the filter would cut short, or a turn it would split over
segments, is refused too (executing less would silently change the policy's action), and the rest of the chunk,
planned from a state that did not come about, is dropped: the next step asks again. A
chunk with NaN, the wrong shape, a server error or no answer within the deadline fails the step with the reason.
``max_failures`` such steps in a row, or ``max_actions`` actions without the task achieved, end the episode.

With ``[twin] resync`` the twin re-registers from observed poses before every new chunk that follows a motion (and
before the first), as the planner's loop does before every step (``services/control/resync.py``): the chunk is asked
for from the corrected state, and the step records the correction. Inside a chunk it does not: the chunk's actions
came from one observation.

A policy signals no stages; the stage (which body the filter allows intended contact with) advances with every grasp
and release the twin's gate reports. The outcome is judged as for every episode: by the simulated world where it
can see the task, else by the twin and then a person's verdict.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from services.control.execution import execute, validate
from services.control.policy_clients import PolicyClient, policy_client
from services.control.records import StepRecord
from services.control.session import EpisodeSession
from shared import keys
from shared.errors import AGError, PolicyError
from shared.geometry import (
    matrix_to_quat,
    quat_angle,
    quat_conjugate,
    quat_from_axis_angle,
    quat_multiply,
    quat_to_matrix,
    quat_to_rotvec,
    rotvec_to_quat,
)
from shared.imaging import decode_png
from shared.messages import Gripper, Proposal, RenderRequest, TwinState, ValidateReply
from shared.settings.control import PolicyConfig
from shared.sim import cell, ur5e

KIN = ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
WORLD_BASE = KIN.world_base[:3, :3]  # the robot base frame's axes in the world frame
BASE_QUAT = matrix_to_quat(WORLD_BASE)


def quat_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), the convention of PyBullet's and most robot stacks' RPY."""
    qx = quat_from_axis_angle((1.0, 0.0, 0.0), roll)
    qy = quat_from_axis_angle((0.0, 1.0, 0.0), pitch)
    qz = quat_from_axis_angle((0.0, 0.0, 1.0), yaw)
    return quat_multiply(qz, quat_multiply(qy, qx))


@dataclass(frozen=True)
class Target:
    """Where one action sends the TCP (world frame), and what it does with the gripper."""

    position: np.ndarray
    orientation: np.ndarray
    gripper: Gripper


def state_vector(fields: list[str], state: TwinState) -> np.ndarray:
    """One observation state entry: joints (6), tcp (base-frame position and axis-angle, 6), gripper (1)."""
    parts: list[np.ndarray] = []
    for field in fields:
        if field == "joints":
            parts.append(np.array(state.joints, dtype=np.float64))
        elif field == "tcp":
            position = WORLD_BASE.T @ (np.array(state.tcp.position) - np.array(cell.ROBOT_BASE))
            in_base = quat_multiply(quat_conjugate(BASE_QUAT), state.tcp.orientation)
            parts += [position, quat_to_rotvec(in_base)]
        else:  # gripper: how far the jaw is closed, 0 open .. 1 closed
            parts.append(np.array([1.0 - min(max(state.opening / ur5e.MAX_OPENING, 0.0), 1.0)]))
    return np.concatenate(parts).astype(np.float32)


def action_target(spec: PolicyConfig, action: np.ndarray, state: TwinState) -> Target:
    """The TCP pose and gripper command one action asks for, from the committed state it acts on."""
    position = np.array(state.tcp.position, dtype=np.float64)
    orientation = np.array(state.tcp.orientation, dtype=np.float64)
    if spec.action == "ee_delta":
        position = position + WORLD_BASE @ (action[:3] * spec.translation_scale)
        if spec.rotation != "none":
            delta = action[3:6] * spec.rotation_scale
            turn = quat_from_rpy(*delta) if spec.rotation == "rpy" else rotvec_to_quat(delta)
            # A rotation delta in the base frame, applied in the world frame: R' = (W_R_B dR W_R_B^T) R.
            world_turn = matrix_to_quat(WORLD_BASE @ quat_to_matrix(turn) @ WORLD_BASE.T)
            orientation = quat_multiply(world_turn, orientation)
    else:
        joints = np.array(action[:6], dtype=np.float64)
        if spec.action == "joint_velocity":
            joints = np.array(state.joints) + joints * spec.control_dt_s
        position, orientation = KIN.tcp_pose(joints)
    gripper: Gripper = "none"
    if spec.gripper_index is not None:
        value = float(action[spec.gripper_index])
        if spec.gripper_closed_when == "above":
            closed = value > spec.gripper_threshold
        else:
            closed = value < spec.gripper_threshold
        if closed != state.gripper_closed:
            gripper = "close" if closed else "open"
    return Target(position=position, orientation=orientation / np.linalg.norm(orientation), gripper=gripper)


def _nest(observation: dict[str, Any], key: str, value: Any) -> None:
    """``images.cam_high`` -> ``{"images": {"cam_high": value}}``; keys without dots stay flat (``observation/x``)."""
    *parents, last = key.split(".")
    node = observation
    for part in parents:
        node = node.setdefault(part, {})
    node[last] = value


@dataclass
class _Result:
    kind: Literal["moved", "refused", "failed", "halted", "missed"]
    state: TwinState | None = None
    validation: ValidateReply | None = None


class PolicyEpisode:
    """Runs one ``policy:<name>`` episode in an episode's session (its services, record, store and events)."""

    def __init__(
        self, session: EpisodeSession, spec: PolicyConfig, client: PolicyClient | None = None
    ) -> None:
        self.session = session
        self.spec = spec
        self.client = client or policy_client(spec)
        self.chunk: np.ndarray | None = None
        self.used = 0  # actions taken from the current chunk
        self.queries = 0
        self.seen: tuple[dict[str, str], list[int]] = (
            {},
            [],
        )  # the last observation's stored images and views

    async def run(self) -> tuple[str, str]:
        session, spec = self.session, self.spec
        task, record = session.task, session.record
        try:
            state = await session.begin()
            stage, failures = 0, 0
            # ``[twin] resync``: when the world last came to rest unregistered (the begin, then every executed action).
            rest_since = time.time() if session.config.resync_enabled else None
            for index in range(spec.max_actions):
                if session.aborted:
                    raise asyncio.CancelledError  # the runner ends an aborted episode and stops the robot
                resynced: dict[str, Any] = {}
                if rest_since is not None and self._needs_query():
                    # Between chunks, as the planner's loop between steps: the next chunk is asked for from the
                    # re-registered state (its rendered views show where the objects are). Never inside a chunk:
                    # its actions were planned from one observation, and a correction under them would change it.
                    synced = await session.resync(state, rest_since)
                    rest_since, state, resynced = None, synced.state, synced.record
                    if synced.halt:
                        return "failed", synced.halt
                step = StepRecord(
                    index=index,
                    stage=stage,
                    stage_name=task.stages[stage].name,
                    stage_step=index,
                    count=1,
                    radius=0.0,
                    theta_deg=0.0,
                    version=state.version,
                    state=state.model_dump(mode="json"),
                    resync=resynced,
                )
                session.event("step_started", index, stage=stage, version=state.version)
                started = time.perf_counter()
                result = await self._step(step, state)
                step.timings_ms["total_ms"] = (time.perf_counter() - started) * 1000
                session.add(step, final=True)
                if result.kind == "halted":
                    return "failed", step.outcome
                if result.kind == "missed" and result.state is not None:  # the robot moved; no stage advance
                    failures, state = 0, result.state
                    continue
                if result.kind != "moved" or result.state is None or result.validation is None:
                    failures += 1
                    if failures >= spec.max_failures:
                        return "failed", (
                            f"policy {spec.name}: {failures} actions in a row refused or failed; the last: "
                            f"{step.outcome}"
                        )
                    continue
                failures, state = 0, result.state
                if session.config.resync_enabled:
                    # The robot is at rest: the next chunk's re-registration looks after this.
                    rest_since = time.time()
                if result.validation.grasped or result.validation.released:
                    stage = min(stage + 1, len(task.stages) - 1)
                    record.stage = stage
                judged = self._judged(index, step, result.validation)
                if judged is not None:
                    return judged
            return "failed", (
                f"policy {spec.name}: step limit of {spec.max_actions} actions reached, the task not achieved"
            )
        finally:
            await self.client.close()

    def _judged(self, index: int, step: StepRecord, validation: ValidateReply) -> tuple[str, str] | None:
        """The outcome once the task is achieved (the world judges where it can see it, else the twin), or None."""
        record, actions = self.session.record, index + 1
        if step.execution.get("task_success"):
            record.judged_by = "world"
            return "succeeded", f"task achieved after {actions} actions of policy {self.spec.name}"
        if step.execution.get("task_success") is None and validation.task_success:
            record.judged_by = "twin"
            return "completed", (
                f"the twin judges the task achieved after {actions} actions of policy {self.spec.name}; awaiting "
                f"a person's verdict (POST /episodes/{record.id}/verdict)"
            )
        return None

    def _needs_query(self) -> bool:
        """Whether the next step asks the policy for a new chunk (none held, or the held one used up)."""
        return self.chunk is None or self.used >= min(len(self.chunk), self.spec.chunk)

    async def _step(self, step: StepRecord, state: TwinState) -> _Result:
        spec, session = self.spec, self.session
        if self._needs_query():
            # No observation (the render workers) or no usable chunk (the server): the step fails with the reason.
            self.chunk = None
            try:
                observation = await self._observe(step, state)
            except AGError as exc:
                step.outcome = f"no observation for policy {spec.name}: {exc.message}"
                return _Result("failed")
            try:
                self.chunk = await self._query(step, observation)
            except PolicyError as exc:
                step.outcome = f"policy {spec.name} gave no action: {exc.message}"
                return _Result("failed")
            self.used = 0
        else:  # what the policy last saw, for the dashboard and the record (content-addressed: no copy)
            step.images, step.active_views = dict(self.seen[0]), list(self.seen[1])
        action = self.chunk[self.used]
        label = f"action {self.used} of chunk {self.queries}"
        self.used += 1
        target = action_target(spec, action, state)
        step.policy.update(
            name=spec.name,
            chunk=self.queries,
            index=self.used - 1,
            action=[round(float(a), 6) for a in action],
            target=[round(float(x), 5) for x in target.position],
            orientation=[round(float(x), 6) for x in target.orientation],
            gripper=target.gripper,
        )
        proposal = Proposal(
            id=1,
            target=tuple(float(x) for x in target.position),
            orientation=tuple(float(x) for x in target.orientation),
        )
        segments = await session.filter(step, state, [proposal])
        candidate = step.candidates[0]
        if candidate.status != "ok" or not segments:
            self.chunk = None  # the rest of the chunk was planned from a state that will not come about
            step.outcome = f"filter refused {label} of policy {spec.name}: {candidate.reason}"
            return _Result("refused")
        segment = segments[0]
        short = quat_angle(segment.orientations[-1], target.orientation)
        if short > 1e-3:
            # The twin turns the tool at most max_segment_turn_deg per segment (the executor's limit): executing less
            # of the turn than the policy asked would change its action, as a prefix would.
            self.chunk = None
            asked = quat_angle(np.array(state.tcp.orientation), target.orientation)
            step.outcome = (
                f"filter refused {label} of policy {spec.name}: a turn of {math.degrees(asked):.1f} deg exceeds "
                f"the twin's per-segment limit (it would turn {math.degrees(asked - short):.1f} deg)"
            )
            return _Result("refused")
        step.chosen = 1
        validation = await validate(session, step, state, segment, target.gripper)
        if not validation.ok or validation.validated is None:
            self.chunk = None
            step.outcome = f"validation rejected {label} of policy {spec.name}: {validation.reason}"
            return _Result("refused")
        # Committed before the robot moves: a crash after this line never loses a step that moved the robot.
        step.outcome = f"validated {label}, executing"
        session.save(step)
        executed = await execute(session, step, state, validation, label)
        if executed.kind == "refused":
            self.chunk = None
            return _Result("refused")
        if executed.kind == "halted":
            return _Result("halted")
        if executed.kind == "missed":  # the twin let go of what the policy's grasp missed; the chunk is void
            self.chunk = None
            return _Result("missed", state=executed.state)
        step.outcome = f"executed {label} of policy {spec.name}" + (
            f", gripper {target.gripper}" if target.gripper != "none" else ""
        )
        if validation.grasped:
            step.outcome += f" (grasped {validation.grasped})"
        if validation.released:
            step.outcome += f" (released {validation.released})"
        return _Result("moved", state=validation.state, validation=validation)

    async def _observe(self, step: StepRecord, state: TwinState) -> dict[str, Any]:
        """The observation the server expects: the rendered views, the state entries, the instruction, extras."""
        spec, session = self.spec, self.session
        observation: dict[str, Any] = {}
        t = time.perf_counter()
        for camera, png in zip(spec.cameras, await self._render(state), strict=True):
            image = decode_png(png)
            if camera.layout == "chw":
                image = np.ascontiguousarray(image.transpose(2, 0, 1))
            _nest(observation, camera.key, image)
            step.images[str(camera.view)] = session.store.put_image(png)
        step.active_views = [c.view for c in spec.cameras]
        self.seen = (dict(step.images), list(step.active_views))
        if spec.cameras:
            step.timings_ms["render_ms"] = (time.perf_counter() - t) * 1000
        for key, fields in spec.state.items():
            _nest(observation, key, state_vector(fields, state))
        prompt = spec.prompt_key if spec.provider == "openpi" else "instruction"
        _nest(observation, prompt, session.record.instruction)
        for key, value in spec.extra.items():
            _nest(observation, key, value)
        return observation

    async def _query(self, step: StepRecord, observation: dict[str, Any]) -> np.ndarray:
        """One inference: the chunk, validated (``PolicyError`` says what was wrong)."""
        t = time.perf_counter()
        self.queries += 1
        try:
            chunk = await self.client.infer(observation)
        finally:
            step.timings_ms["policy_ms"] = (time.perf_counter() - t) * 1000
        metadata = self.client.metadata
        step.policy["query"] = {
            "chunk": self.queries,
            "shape": list(chunk.shape),
            "metadata": {k: v for k, v in metadata.items() if isinstance(v, str | int | float | bool)},
        }
        return chunk

    async def _render(self, state: TwinState) -> list[bytes]:
        """The configured views of the committed state, in the cameras' order (one request per image size)."""
        spec, session = self.spec, self.session
        images: dict[tuple[int, int, int], bytes] = {}
        sizes = sorted({(c.width, c.height) for c in spec.cameras})
        for width, height in sizes:
            views = sorted({c.view for c in spec.cameras if (c.width, c.height) == (width, height)})
            reply = await session.bus.request(
                keys.RENDER_VIEWS.any_instance(session.config.cell),
                keys.RENDER_VIEWS,
                RenderRequest(
                    episode_id=session.record.id,
                    version=state.version,
                    views=views,
                    segments=[],
                    width=width,
                    height=height,
                ),
                timeout=session.config.render.timeout_s,
            )
            for image in reply.images:
                images[(image.view, width, height)] = image.png
        missing = [c.view for c in spec.cameras if (c.view, c.width, c.height) not in images]
        if missing:
            raise PolicyError(f"policy {spec.name}: the render workers drew no view {missing}")
        return [images[(c.view, c.width, c.height)] for c in spec.cameras]
