"""``[executor]``: backends, the workspace box, motion limits and the divergence monitor; ``[executor.rtde]``: the
UR5e over ur_rtde; ``[executor.sim]``: the simulated world's reality gap."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, model_validator

from shared.config import ConfigModel
from shared.sim import cell, ur5e

Backend = Literal["sim", "rtde", "dry-run"]


class WorkspaceBox(ConfigModel):
    """Every waypoint must lie inside this box (world frame, metres)."""

    min: tuple[float, float, float] = (-0.55, -0.32, 0.705)
    max: tuple[float, float, float] = (0.55, 0.30, 1.30)

    @model_validator(mode="after")
    def _ordered(self) -> WorkspaceBox:
        if any(lo >= hi for lo, hi in zip(self.min, self.max, strict=True)):
            raise ValueError(f"workspace min {self.min} must be below max {self.max} on every axis")
        return self


class SimWorldConfig(ConfigModel):
    """The simulated world standing in for the real cell: the twin's scene with a reality gap (paper §V-D)."""

    position_noise: float = Field(0.002, ge=0, description="std of object position errors, metres")
    yaw_noise_deg: float = Field(1.0, ge=0, description="std of object yaw errors, degrees")
    friction_scale: tuple[float, float] = Field((0.9, 1.1), description="friction multiplied by U(lo, hi)")
    mass_scale: tuple[float, float] = Field((0.9, 1.1), description="mass multiplied by U(lo, hi)")
    calibration_offset: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="robot base offset, metres"
    )
    settle_steps: int = Field(60, ge=0, description="physics steps after a gripper action or a stop")
    particle_settle_steps: int = Field(
        600,
        ge=0,
        description="at most this many extra steps after a segment until a released body and the particles are at rest",
    )
    realtime: bool = Field(
        False,
        description="pace a segment at its time law's duration, as the UR5e would take it (false: as fast as the "
        "physics runs); what plan-ahead and `ag bench episode` need to measure robot time honestly",
    )


class RtdeConfig(ConfigModel):
    """The real UR5e through ur_rtde (RTDEControlInterface + RTDEReceiveInterface, servoL at ``frequency_hz``)."""

    host: str | None = Field(
        None, description="the robot controller's address (required for the rtde backend)"
    )
    frequency_hz: float = Field(125.0, gt=0, le=500, description="servo and RTDE rate (the paper: 125 Hz)")
    gripper: Literal["robotiq", "none"] = Field(
        "robotiq", description="gripper driver: robotiq (URCap socket) or none"
    )
    gripper_port: int = Field(63352, ge=1, le=65535, description="the Robotiq URCap's socket port")
    gripper_speed: float = Field(0.5, gt=0, le=1, description="finger speed, fraction of the maximum")
    gripper_force: float = Field(0.5, gt=0, le=1, description="grip force, fraction of the maximum")
    gripper_timeout_s: float = Field(5.0, gt=0, description="longest a gripper move may take")
    tcp_offset: tuple[float, float, float, float, float, float] = Field(
        (0.0, 0.0, ur5e.TCP_OFFSET, 0.0, 0.0, 0.0),
        description="TCP set on the controller (flange frame, m and rotation vector): must be the twin's TCP",
    )
    base_position: tuple[float, float, float] = Field(
        cell.ROBOT_BASE, description="the robot's Base frame origin in the world frame, m"
    )
    base_yaw_deg: float = Field(
        math.degrees(cell.ROBOT_BASE_YAW),
        description="rotation of the robot's Base frame about world z, degrees",
    )
    servo_lookahead_s: float = Field(0.1, ge=0.03, le=0.2, description="servoL lookahead time")
    servo_gain: float = Field(300.0, ge=100, le=2000, description="servoL proportional gain")
    watchdog_hz: float = Field(
        10.0,
        ge=10,
        description="the controller stops the program when the driver is silent longer than 1/this",
    )
    start_tolerance: float = Field(
        0.003, gt=0, description="largest distance from the actual TCP to a segment's first waypoint, m"
    )
    start_joint_tolerance: float = Field(
        0.02, gt=0, description="an episode begins only with every joint this close to the scene's start, rad"
    )
    settle_tolerance: float = Field(
        0.001, gt=0, description="TCP distance to the last target that ends a segment, m"
    )
    settle_timeout_s: float = Field(0.5, ge=0, description="longest hold on the last target before stopping")
    stale_after_s: float = Field(
        0.1, gt=0, description="no new robot state for this long means the connection is lost"
    )
    connect_timeout_s: float = Field(
        20.0, gt=0, description="longest a connection (and script upload) may take"
    )
    reconnect_attempts: int = Field(
        3, ge=1, description="connection attempts before a begin or execute fails"
    )
    reconnect_interval_s: float = Field(1.0, ge=0, description="pause between connection attempts")
    release_after_s: float = Field(
        30.0,
        gt=0,
        description="idle time after which the robot is given back (reconnected on the next request)",
    )
    realtime_priority: int = Field(
        80,
        ge=0,
        le=99,
        description="SCHED_FIFO priority of the driver process's 125 Hz loop (0: normal scheduling); without the "
        "right (CAP_SYS_NICE) it falls back to nice -10, then to normal, and health says which it got",
    )
    cpu: int | None = Field(
        None, ge=0, description="pin the driver process to this CPU core (a core kept free of other work)"
    )
    safety_limit_check: bool = Field(
        True,
        description="ask the controller (isPoseWithinSafetyLimits) about a segment's ends and corners first",
    )


class ExecutorConfig(ConfigModel):
    instance: str = Field("main", description="instance name in the executor keys")
    backend: Backend = Field(
        "sim",
        description="default backend: sim (simulated world), rtde (the UR5e) or dry-run (moves nothing)",
    )
    backends: list[Backend] = Field(
        default_factory=lambda: ["sim", "dry-run"], description="backends an episode may pick"
    )
    workspace: WorkspaceBox = Field(default_factory=WorkspaceBox)
    max_tool_speed: float = Field(0.25, gt=0, le=3.0, description="m/s along a segment")
    max_tool_acceleration: float = Field(1.0, gt=0, le=150.0, description="m/s^2 along a segment")
    max_tool_angular_speed: float = Field(1.0, gt=0, le=6.0, description="rad/s of the TCP orientation")
    max_joint_speed: float = Field(1.0, gt=0, le=3.14, description="rad/s of any joint along a segment")
    max_segment_rotation_deg: float = Field(
        120.0, gt=0, lt=180, description="largest orientation change one segment may make, degrees"
    )
    max_start_offset: float = Field(
        0.02, gt=0, description="largest distance from the robot's TCP to a segment's first waypoint, m"
    )
    stop_deceleration: float = Field(4.0, gt=0, le=150.0, description="m/s^2 of the controlled stop on abort")
    stop_timeout_s: float = Field(
        2.0,
        gt=0,
        le=30.0,
        description="a segment still running this long after a stop faults the executor and cuts the link to the "
        "robot (its controller's watchdog stops the arm)",
    )
    control_hz: float = Field(
        125.0,
        gt=0,
        le=500,
        description="sample rate of the time law on sim and dry-run (rtde: rtde.frequency_hz)",
    )
    max_segment_length: float = Field(0.40, gt=0, description="longest path one segment may travel, metres")
    max_waypoint_gap: float = Field(
        0.03, gt=0, description="largest distance between consecutive waypoints, metres"
    )
    divergence_tcp: float = Field(
        0.02, gt=0, description="TCP divergence from the twin that stops the episode, m"
    )
    divergence_tcp_deg: float = Field(
        10.0, gt=0, description="TCP orientation divergence from the twin that stops the episode, degrees"
    )
    divergence_objects: float = Field(
        0.05, gt=0, description="object divergence from the twin that stops the episode, m"
    )
    missed_grasp: Literal["retry", "halt"] = Field(
        "retry",
        description="a grasp the twin validated whose jaw closed on nothing, the TCP and every object within the "
        "divergence limits: retry (the episode goes on: control has the twin let go of the body and re-register, "
        "and the stage plans again from there) or halt (stop the episode, as any other divergence)",
    )
    sim: SimWorldConfig = Field(default_factory=SimWorldConfig)
    rtde: RtdeConfig = Field(default_factory=RtdeConfig)

    @model_validator(mode="after")
    def _default_allowed(self) -> ExecutorConfig:
        if self.backend not in self.backends:
            raise ValueError(f"backend {self.backend!r} must be one of backends {self.backends}")
        if "rtde" in self.backends and not self.rtde.host:
            raise ValueError(
                "backends includes rtde: set executor.rtde.host to the robot controller's address"
            )
        return self
