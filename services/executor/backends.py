"""Robot backends behind one small interface: begin an episode, execute a validated segment, observe, stop, close.

- ``SimWorldBackend``: a separate PyBullet world standing in for the real cell, built from the twin's scene with a
  configurable reality gap (object pose noise, friction and mass scaling, calibration offset). Task success is judged
  here, in the world, not in the twin. Results on it are simulation results.
- ``DryRunBackend``: checks and records, moves nothing; the "robot" is wherever it was last commanded.

The executor service calls a backend from one thread at a time.
"""

from __future__ import annotations

import abc
import hashlib
import math
from dataclasses import dataclass

import numpy as np

from services.executor.config import SimWorldConfig
from shared import tasks
from shared.errors import KinematicsError, SafetyError
from shared.geometry import quat_from_yaw, quat_multiply
from shared.messages import BodySpec, BodyState, Gripper, Pose, SceneSpec, Segment
from shared.sim import cell, ur5e
from shared.sim.world import World


@dataclass
class Observation:
    tcp: Pose
    bodies: list[BodyState] | None  # None where the backend cannot see objects (a real robot, dry run)
    attached: str | None = None


class RobotBackend(abc.ABC):
    name: str

    @abc.abstractmethod
    def begin(self, scene: SceneSpec) -> Observation: ...

    @abc.abstractmethod
    def execute(self, segment: Segment, gripper: Gripper) -> Observation: ...

    @abc.abstractmethod
    def observe(self) -> Observation: ...

    def success(self) -> tuple[bool, str] | None:
        """The task outcome judged on this backend's world, where it can be judged."""
        return None

    def stop(self) -> None:
        """Stop any motion now (abort)."""

    def close(self) -> None:
        """Release the robot / world."""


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

    def __init__(self, config: SimWorldConfig, max_tool_speed: float, max_joint_step: float = 1.0) -> None:
        self.config = config
        self.max_tool_speed = max_tool_speed
        self.max_joint_step = max_joint_step
        self.world: World | None = None
        self.task: tasks.TaskSpec | None = None
        self.scene: SceneSpec | None = None

    def begin(self, scene: SceneSpec) -> Observation:
        self.close()
        self.task = tasks.load_task(scene.task)
        self.scene = perturb(scene, self.config)
        self.world = World(self.scene)
        self.world.step(30)  # let the perturbed objects come to rest
        return self.observe()

    def _world(self) -> World:
        if self.world is None:
            raise SafetyError("the simulated world has no episode: begin one first")
        return self.world

    def execute(self, segment: Segment, gripper: Gripper) -> Observation:
        world = self._world()
        substeps = world.substeps_for(segment.waypoints, self.max_tool_speed)
        try:
            world.follow(
                segment.waypoints,
                segment.orientations,
                substeps=substeps,
                max_joint_step=self.max_joint_step,
            )
        except KinematicsError as exc:
            raise SafetyError(f"the world robot cannot follow the segment: {exc}") from None
        world.gripper_action(gripper, tasks.GRASP_REACH)
        world.step(self.config.settle_steps)
        return self.observe()

    def observe(self) -> Observation:
        world = self._world()
        position, orientation = world.tcp()
        return Observation(
            tcp=Pose(position=tuple(position), orientation=tuple(orientation)),
            bodies=world.body_states(),
            attached=world.attached,
        )

    def success(self) -> tuple[bool, str] | None:
        world = self._world()
        assert self.task is not None and self.scene is not None
        poses = {name: world.pose(name) for name in world.movable()}
        return tasks.succeeded(self.task, self.scene, poses, world.attached, world.particle_positions())

    def close(self) -> None:
        if self.world is not None:
            self.world.close()
            self.world = None


class DryRunBackend(RobotBackend):
    """Moves nothing: records what would have been executed."""

    name = "dry-run"

    def __init__(self) -> None:
        self.tcp: Pose | None = None
        self.executed: list[tuple[Segment, Gripper]] = []

    def begin(self, scene: SceneSpec) -> Observation:
        kin = ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
        position, orientation = kin.tcp_pose(scene.robot_joints)
        self.tcp = Pose(position=tuple(position), orientation=tuple(orientation))
        self.executed = []
        return self.observe()

    def execute(self, segment: Segment, gripper: Gripper) -> Observation:
        self.executed.append((segment, gripper))
        self.tcp = Pose(position=tuple(segment.waypoints[-1]), orientation=tuple(segment.orientations[-1]))
        return self.observe()

    def observe(self) -> Observation:
        if self.tcp is None:
            raise SafetyError("dry run has no episode: begin one first")
        return Observation(tcp=self.tcp, bodies=None)


def make_backend(name: str, sim: SimWorldConfig, max_tool_speed: float) -> RobotBackend:
    if name == "sim":
        return SimWorldBackend(sim, max_tool_speed)
    if name == "dry-run":
        return DryRunBackend()
    raise SafetyError(f"unknown executor backend {name!r}")
