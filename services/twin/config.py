"""``[twin]``: the digital twin's settings."""

from __future__ import annotations

from pydantic import Field

from shared.config import ConfigModel


class TwinConfig(ConfigModel):
    instance: str = Field("main", description="instance name in the twin's keys")
    waypoint_spacing: float = Field(
        0.01, gt=0.001, le=0.1, description="linear interpolation spacing, metres"
    )
    min_prefix_waypoints: int = Field(3, ge=2, description="a kept prefix needs at least this many waypoints")
    contact_slop: float = Field(0.001, ge=0, description="penetration below this (metres) counts as touching")
    penetration_tolerance: float = Field(
        0.005, ge=0, description="allowed penetration of the intended target"
    )
    physics_margin: float = Field(
        0.003,
        ge=0,
        description="extra contact depth the physics gate allows over the filter (dynamics jitter)",
    )
    max_contact_force: float = Field(
        8.0, gt=0, description="a non-target contact pressing harder than this (N) fails validation"
    )
    max_joint_step: float = Field(0.6, gt=0, description="largest joint change between waypoints (rad)")
    tool_speed: float = Field(
        0.25, gt=0, le=3.0, description="TCP speed validation executes at, m/s (the executor's)"
    )
    settle_steps: int = Field(60, ge=0, description="physics steps after the gripper action")
    reach_tolerance: float = Field(
        0.01, gt=0, description="validation fails if the TCP ends farther than this"
    )
    disturbance_tolerance: float = Field(
        0.01, gt=0, description="a non-target body moved farther fails validation"
    )
