"""An episode's frames at a fixed rate along what the robot actually did.

The robot moves only while it executes a validated segment; between segments it stands still while the loop plans
(seconds of VLM time a policy should not learn to wait for). The episode's motion is therefore the executed segments'
time laws laid end to end: segment i runs from ``start_i`` to ``start_i + duration_i`` on that timeline, and frame k
is at ``t_k = k / fps`` exactly, for k = 0 .. floor(sum(duration_i) * fps). A held step, a rejected validation, a
refused or halted segment and a step discarded after plan-ahead moved nothing the record can follow, so they add no
frame. A segment's time law is the one the executor ran it on (``StepRecord.execution["timing"]``: the path position
of each 125 Hz sample, ``shared.messages.SegmentTiming``); a record made before the executor reported it gets the
same law recomputed with the executor's own planner under the configured limits (``timing_recomputed`` counts them).

Per frame:

- ``joints``: the six arm joints at ``t_k``, followed through the UR5e's analytic IK from the joints the segment began
  at, sample by sample (as ``services/executor/motion.joint_speed`` does), linear between the two samples around
  ``t_k``;
- ``gripper``: 0 open, 1 closed: the jaw as the segment found it; a segment's gripper command acts after its arrival,
  so the frame at the very end of the last segment shows it done;
- ``scene``: the twin's state at ``t_k`` for rendering: the held body carried rigidly by the TCP (its grasp pose),
  every other body between its poses before and after the segment by the segment's progress.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.control.records import EpisodeRecord, StepRecord
from services.executor import motion
from shared.errors import ConfigError
from shared.geometry import matrix_pose, normalize, pose_matrix, slerp
from shared.messages import Pose, TwinState
from shared.settings.project import ProjectConfig
from shared.sim import cell
from shared.sim.ur5e import UR5eKinematics

JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
MAX_JOINT_STEP = 0.5  # rad between two 8 ms samples: the executor's joint-speed check follows IK the same way


@dataclass
class Segment:
    """One executed segment on the episode's motion timeline."""

    step: int  # the step that executed it
    start: float  # s on the timeline
    dt: float
    positions: np.ndarray  # (k, 3) TCP per sample
    orientations: np.ndarray  # (k, 4)
    progress: np.ndarray  # (k,) path position per sample
    joints: np.ndarray  # (k, 6) per sample
    before: TwinState
    after: TwinState | None  # the state the next step planned from (None after the last step)
    gripper_before: float
    gripper_after: float
    recomputed: bool  # the time law was recomputed (no recorded timing)
    world_tcp: tuple[float, float, float] | None  # where the robot's TCP ended, as the executor measured it

    @property
    def duration(self) -> float:
        return (len(self.progress) - 1) * self.dt

    @property
    def end(self) -> float:
        return self.start + self.duration


@dataclass
class Frame:
    index: int
    timestamp: float
    joints: np.ndarray  # (6,) float64
    gripper: float
    segment: Segment
    fraction: float  # 0..1 along the segment's samples


@dataclass
class EpisodeFrames:
    record: EpisodeRecord
    fps: int
    segments: list[Segment]
    frames: list[Frame] = field(default_factory=list)

    @property
    def duration(self) -> float:
        return self.segments[-1].end if self.segments else 0.0

    @property
    def timing_recomputed(self) -> int:
        return sum(s.recomputed for s in self.segments)


def executed(step: StepRecord) -> bool:
    """The step's segment ran to its end: the executor answered ok, or the grasp closed on nothing (the arm still
    went the whole way; ``missed_grasp``). An aborted or diverged segment is not followed: where it stopped is not
    recorded."""
    execution = step.execution
    return bool(execution) and bool(execution.get("ok") or execution.get("missed_grasp"))


def _gripper_command(step: StepRecord) -> str:
    return str(step.signals.get("gripper") or step.policy.get("gripper") or "none")


def _limits(config: ProjectConfig) -> motion.MotionLimits:
    executor = config.executor
    return motion.MotionLimits(
        tool_speed=executor.max_tool_speed,
        tool_acceleration=executor.max_tool_acceleration,
        tool_angular_speed=executor.max_tool_angular_speed,
        joint_speed=executor.max_joint_speed,
    )


def _samples(
    waypoints: np.ndarray, orientations: np.ndarray, progress: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The poses at path positions ``progress``: the lerp and exact SLERP of ``motion.plan``'s samples."""
    last = len(waypoints) - 1
    positions, quats = [], []
    for p in progress:
        i = min(math.floor(p), last - 1) if last > 0 else 0
        f = float(p - i) if last > 0 else 0.0
        if last == 0 or f >= 1.0:
            j = min(i + 1, last)
            positions.append(waypoints[j])
            quats.append(orientations[j])
        else:
            positions.append(waypoints[i] + f * (waypoints[i + 1] - waypoints[i]))
            quats.append(motion.slerp_exact(orientations[i], orientations[i + 1], f))
    return np.array(positions), np.array(quats)


def _follow(
    kin: UR5eKinematics, start: np.ndarray, positions: np.ndarray, quats: np.ndarray, step: int
) -> np.ndarray:
    q = np.asarray(start, dtype=np.float64)
    joints = []
    for k, (p, o) in enumerate(zip(positions, quats, strict=True)):
        solution = kin.ik(p, o, q, MAX_JOINT_STEP)
        if solution is None:
            raise ConfigError(
                f"step {step}: sample {k} of its executed segment has no IK solution near the arm"
            )
        joints.append(solution)
        q = solution
    return np.array(joints)


def segments_of(record: EpisodeRecord, config: ProjectConfig) -> list[Segment]:
    """The episode's executed segments, in order, on one timeline."""
    kin = UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
    steps = [s for s in record.steps if s.state is not None]
    out: list[Segment] = []
    start = 0.0
    for n, step in enumerate(steps):
        if not executed(step) or step.chosen is None:
            continue
        chosen = next((s for s in step.segments if s.get("id") == step.chosen), None)
        if chosen is None:
            raise ConfigError(
                f"episode {record.id} step {step.index}: the executed segment is not in the record"
            )
        waypoints = np.asarray(chosen["waypoints"], dtype=np.float64).reshape(-1, 3)
        orientations = np.asarray(chosen["orientations"], dtype=np.float64).reshape(-1, 4)
        before = TwinState.model_validate(step.state)
        timing = step.execution.get("timing")
        if timing:
            dt, progress = float(timing["dt"]), np.asarray(timing["progress"], dtype=np.float64)
            start_joints = np.asarray(timing.get("joints") or before.joints, dtype=np.float64)
        else:  # a record from before the executor reported its time law: the same planner, the configured limits
            trajectory, _ = motion.plan_within_limits(
                waypoints, orientations, _limits(config), 1.0 / config.executor.control_hz, kin,
                np.asarray(before.joints),
            )  # fmt: skip
            dt, progress = trajectory.dt, trajectory.progress
            start_joints = np.asarray(before.joints, dtype=np.float64)
        positions, quats = _samples(waypoints, orientations, progress)
        after = next(
            (
                TwinState.model_validate(s.state)
                for s in steps[n + 1 :]
                if s.state["version"] != before.version
            ),
            None,
        )
        command = _gripper_command(step)
        closed_before = 1.0 if before.gripper_closed else 0.0
        if after is not None:
            closed_after = 1.0 if after.gripper_closed else 0.0
        else:
            closed_after = {"close": 1.0, "open": 0.0}.get(command, closed_before)
        tcp = step.execution.get("tcp")
        segment = Segment(
            step=step.index,
            start=start,
            dt=dt,
            positions=positions,
            orientations=quats,
            progress=progress,
            joints=_follow(kin, start_joints, positions, quats, step.index),
            before=before,
            after=after,
            gripper_before=closed_before,
            gripper_after=closed_after,
            recomputed=not timing,
            world_tcp=None if not tcp else (float(tcp[0]), float(tcp[1]), float(tcp[2])),
        )
        out.append(segment)
        start = segment.end
    return out


def frame_count(duration: float, fps: int) -> int:
    """Frames at k / fps for every k with k / fps <= duration (the first at 0)."""
    return math.floor(duration * fps + 1e-9) + 1


def episode_frames(record: EpisodeRecord, config: ProjectConfig, fps: int) -> EpisodeFrames:
    """Every frame of ``record`` at ``fps`` along its executed segments; none when nothing was executed."""
    segments = segments_of(record, config)
    result = EpisodeFrames(record=record, fps=fps, segments=segments)
    if not segments:
        return result
    total = result.duration
    i = 0
    for k in range(frame_count(total, fps)):
        t = k / fps
        while i < len(segments) - 1 and t >= segments[i].end - 1e-12:
            i += 1
        segment = segments[i]
        local = min(max(t - segment.start, 0.0), segment.duration)
        position = local / segment.dt
        j = min(math.floor(position), len(segment.progress) - 1)
        f = position - j
        if j + 1 < len(segment.progress):
            joints = (1 - f) * segment.joints[j] + f * segment.joints[j + 1]
        else:
            joints, f = segment.joints[-1], 0.0
        at_end = i == len(segments) - 1 and local >= segment.duration - 1e-12
        gripper = segment.gripper_after if at_end else segment.gripper_before
        fraction = 1.0 if segment.duration == 0 else local / segment.duration
        result.frames.append(Frame(k, t, np.asarray(joints), gripper, segment, fraction))
    return result


def scene_state(frame: Frame, kin: UR5eKinematics) -> TwinState:
    """The twin's state at ``frame`` (for rendering it): the arm at its joints, the held body on the TCP, the other
    bodies between their poses before and after the segment."""
    segment = frame.segment
    before, after = segment.before, segment.after
    tcp = kin.tcp_matrix(frame.joints)
    position, orientation = kin.tcp_pose(frame.joints)
    ends = {b.name: b for b in after.bodies} if after is not None else {}
    bodies = []
    for body in before.bodies:
        moved = body
        end = ends.get(body.name)
        if body.name == before.attached and before.grasp is not None:
            carried = tcp @ pose_matrix(before.grasp.position, before.grasp.orientation)
            at, turned = matrix_pose(carried)
            moved = body.model_copy(update={"position": tuple(at), "orientation": tuple(turned)})
        elif end is not None and frame.fraction > 0:
            f = frame.fraction
            update: dict[str, object] = {
                "position": tuple((1 - f) * np.array(body.position) + f * np.array(end.position)),
                "orientation": tuple(
                    normalize(slerp(np.array(body.orientation), np.array(end.orientation), f))
                ),
            }
            if body.joint is not None and end.joint is not None:
                update["joint"] = (1 - f) * body.joint + f * end.joint
            moved = body.model_copy(update=update)
        bodies.append(moved)
    jaw_after = after.opening if after is not None else before.opening
    at_end = frame.gripper != segment.gripper_before
    return before.model_copy(
        update={
            "joints": [float(x) for x in frame.joints],
            "tcp": Pose(
                position=tuple(float(x) for x in position), orientation=tuple(float(x) for x in orientation)
            ),
            "bodies": bodies,
            "opening": jaw_after if at_end else before.opening,
            "gripper_closed": bool(frame.gripper),
        }
    )
