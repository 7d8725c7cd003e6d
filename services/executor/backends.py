"""Robot backends behind one small interface: begin an episode, execute a validated segment, observe, stop, close.

- ``SimWorldBackend``: a separate PyBullet world standing in for the real cell, built from the twin's scene with a
  configurable reality gap (object pose noise, friction and mass scaling, calibration offset). Task success is judged
  here, in the world, not in the twin. Results on it are simulation results.
- ``DryRunBackend``: checks and records, moves nothing; the "robot" is wherever it was last commanded.
- ``RtdeBackend`` (``rtde_backend.py``): the real UR5e over ur_rtde.

The executor picks one by name through ``registry.make_backend``; no backend imports the registry or another backend.

Every backend executes the same ``motion.Trajectory``: the validated waypoints timed by the executor (one sample
per control period). The executor service calls a backend from one thread at a time, except ``stop``, which may come
from any thread while a segment runs and must make it end early (``Observation.aborted``).
"""

from __future__ import annotations

import abc
import hashlib
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from services.executor.motion import Trajectory
from shared import tasks
from shared.errors import KinematicsError, SafetyError, StateError
from shared.geometry import quat_from_yaw, quat_multiply
from shared.messages import BodySpec, BodyState, Gripper, Pose, SceneSpec, Segment
from shared.settings.executor import SimWorldConfig
from shared.sim import cell, ur5e
from shared.sim.world import World


@dataclass
class Observation:
    tcp: Pose
    bodies: list[BodyState] | None  # None where the backend cannot see objects (a real robot, dry run)
    attached: str | None = None
    joints: np.ndarray | None = None  # the arm's joints where known (the joint-speed check starts from them)
    holding: bool | None = None  # the gripper holds something (after a close); None: not measured
    aborted: str | None = None  # the segment ended early, and why (protective stop, abort, lost connection)
    detail: str = ""
    # Bodies the robot or the body it holds touched during the segment, where the backend can tell which (the
    # simulated world); a real robot's force signal does not say which body: empty there.
    touched: list[str] = field(default_factory=list)
    particles: np.ndarray | None = None  # (n, 3) the liquid's particle centres, where the backend has a world


class RobotBackend(abc.ABC):
    name: str

    @property
    def period(self) -> float:
        """The control period the trajectory is sampled at, seconds."""
        return 1.0 / 125.0

    def kinematics(self) -> ur5e.UR5eKinematics:
        return ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)

    @abc.abstractmethod
    def begin(self, scene: SceneSpec) -> Observation: ...

    @abc.abstractmethod
    def execute(self, segment: Segment, gripper: Gripper, trajectory: Trajectory) -> Observation: ...

    @abc.abstractmethod
    def observe(self) -> Observation: ...

    def success(self) -> tuple[bool, str] | None:
        """The task outcome judged on this backend's world, where it can be judged."""
        return None

    def world_scene(self) -> SceneSpec | None:
        """The scene of a world whose truth this backend can see (the simulated world's), else None."""
        return None

    def stop(self) -> None:
        """Stop any motion now (abort); callable from any thread.

        Raises ``StopFailed`` when the stop cannot be delivered: the caller then cuts the link (``kill``).
        """

    def kill(self) -> None:
        """Cut the link to the robot at once, from any thread: for a stop that was not delivered or not acted on.

        A real robot's controller stops the arm by its own watchdog when its commander goes silent.
        """
        self.stop()

    def close(self) -> None:
        """Release the robot / world."""

    def health(self) -> dict[str, str | int | float | bool | None]:
        return {}


def _seed(scene: SceneSpec) -> int:
    digest = hashlib.sha256(f"world|{scene.task}|{scene.seed}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


def perturb(scene: SceneSpec, config: SimWorldConfig) -> SceneSpec:
    """The world differs from the twin: object poses, friction and masses (seeded by the scene)."""
    rng = np.random.default_rng(_seed(scene))
    bodies: list[BodySpec] = []
    for body in scene.bodies:
        if body.mass <= 0:
            bodies.append(body)
            continue
        x, y, z = body.pose.position
        dx, dy = rng.normal(0.0, config.position_noise, 2)
        cx, cy, cz = config.calibration_offset
        yaw = math.radians(float(rng.normal(0.0, config.yaw_noise_deg)))
        orientation = quat_multiply(quat_from_yaw(yaw), np.array(body.pose.orientation))
        bodies.append(
            body.model_copy(
                update={
                    "pose": Pose(position=(x + dx - cx, y + dy - cy, z - cz), orientation=tuple(orientation)),
                    "friction": body.friction * float(rng.uniform(*config.friction_scale)),
                    "mass": body.mass * float(rng.uniform(*config.mass_scale)),
                }
            )
        )
    return scene.model_copy(update={"bodies": bodies})


class SimWorldBackend(RobotBackend):
    name = "sim"

    def __init__(
        self, config: SimWorldConfig, control_hz: float = 125.0, max_joint_step: float = 1.0
    ) -> None:
        self.config = config
        self.control_hz = control_hz
        self.max_joint_step = max_joint_step
        self.world: World | None = None
        self.task: tasks.TaskSpec | None = None
        self.scene: SceneSpec | None = None
        self._stop = threading.Event()

    @property
    def period(self) -> float:
        return 1.0 / self.control_hz

    def begin(self, scene: SceneSpec) -> Observation:
        self.close()
        self._stop.clear()
        self.task = tasks.load_task(scene.task)
        self.scene = perturb(scene, self.config)
        self.world = World(self.scene)
        self.world.step(30)  # let the perturbed objects come to rest
        return self.observe()

    def _world(self) -> World:
        if self.world is None:
            raise SafetyError("the simulated world has no episode: begin one first")
        return self.world

    def execute(self, segment: Segment, gripper: Gripper, trajectory: Trajectory) -> Observation:
        world = self._world()
        # The world's robot follows the same timed samples the real one would: one sample per control period.
        substeps = max(1, round(trajectory.dt / world.time_step))
        reached = [0]
        started = time.monotonic()
        touched: set[str] = set()

        def check(index: int) -> None:
            reached[0] = index
            touched.update(world.touched_by_robot())
            if self.config.realtime:  # sample k is due at k dt, as on the robot's controller
                self._stop.wait(max(0.0, started + index * trajectory.dt - time.monotonic()))
            if self._stop.is_set():
                raise _Stopped

        try:
            world.follow(
                trajectory.positions,
                trajectory.orientations,
                substeps=substeps,
                max_joint_step=self.max_joint_step,
                check=check,
            )
        except KinematicsError as exc:
            raise SafetyError(f"the world robot cannot follow the segment: {exc}") from None
        except _Stopped:
            world.hold()  # stop where the arm is
            world.step(self.config.settle_steps)
            return self._observation(
                aborted=f"abort requested: segment aborted after {reached[0]}/{len(trajectory) - 1} samples"
            )
        world.finish_segment(
            gripper, tasks.GRASP_REACH, self.config.settle_steps, self.config.particle_settle_steps
        )
        touched.update(world.touched_by_robot())  # the gripper's action at the end
        observation = self._observation(detail=f"{len(trajectory)} samples at {1 / trajectory.dt:.0f} Hz")
        observation.touched = sorted(touched)
        if gripper == "close":
            observation.holding = world.attached is not None
        return observation

    def _observation(self, **extra: object) -> Observation:
        world = self._world()
        position, orientation = world.tcp()
        return Observation(
            tcp=Pose(position=tuple(position), orientation=tuple(orientation)),
            bodies=world.body_states(),
            attached=world.attached,
            joints=world.joint_positions(),
            particles=world.particle_positions() if world.particle_ids else None,
            **extra,  # type: ignore[arg-type]
        )

    def observe(self) -> Observation:
        return self._observation()

    def stop(self) -> None:
        self._stop.set()

    def world_scene(self) -> SceneSpec | None:
        return self.scene

    def success(self) -> tuple[bool, str] | None:
        world = self._world()
        if self.task is None or self.scene is None:
            raise StateError("the simulated world holds no scene: begin an episode first")
        poses = {name: world.pose(name) for name in world.movable()}
        return tasks.succeeded(self.task, self.scene, poses, world.attached, world.particle_positions())

    def close(self) -> None:
        if self.world is not None:
            self.world.close()
            self.world = None


class _Stopped(Exception):
    pass


class DryRunBackend(RobotBackend):
    """Moves nothing: records what would have been executed (the segment and its timed samples)."""

    name = "dry-run"

    def __init__(self, control_hz: float = 125.0) -> None:
        self.control_hz = control_hz
        self.tcp: Pose | None = None
        self.joints: np.ndarray | None = None
        self.executed: list[tuple[Segment, Gripper, Trajectory]] = []

    @property
    def period(self) -> float:
        return 1.0 / self.control_hz

    def begin(self, scene: SceneSpec) -> Observation:
        kin = self.kinematics()
        self.joints = np.array(scene.robot_joints, dtype=np.float64)
        position, orientation = kin.tcp_pose(self.joints)
        self.tcp = Pose(position=tuple(position), orientation=tuple(orientation))
        self.executed = []
        return self.observe()

    def execute(self, segment: Segment, gripper: Gripper, trajectory: Trajectory) -> Observation:
        self.executed.append((segment, gripper, trajectory))
        if self.joints is not None:
            q = self.kinematics().ik(segment.waypoints[-1], segment.orientations[-1], self.joints)
            self.joints = q if q is not None else None
        self.tcp = Pose(position=tuple(segment.waypoints[-1]), orientation=tuple(segment.orientations[-1]))
        return self.observe()

    def observe(self) -> Observation:
        if self.tcp is None:
            raise SafetyError("dry run has no episode: begin one first")
        return Observation(tcp=self.tcp, bodies=None, joints=self.joints)
