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
    max_waypoint_turn_deg: float = Field(
        4.0, gt=0, le=30, description="orientation change between consecutive waypoints, degrees"
    )
    max_segment_turn_deg: float = Field(
        120.0,
        gt=0,
        le=180,
        description="a segment turns the tool at most this far towards the stage's orientation target, degrees "
        "(the executor's max_segment_rotation_deg should not be smaller)",
    )
    tool_angular_speed: float = Field(
        1.0, gt=0, le=3.0, description="fastest tool rotation validation executes, rad/s"
    )
    held_slack: float = Field(
        0.005,
        gt=0,
        description="how far the TCP may leave a held link's joint axis (metres) before it detaches",
    )
    held_turn_slack_deg: float = Field(
        3.0, gt=0, description="how far the TCP may turn while holding a link before it detaches, degrees"
    )
    carried_slide: float = Field(
        0.03,
        gt=0,
        description="how far a body riding on a moved one (a screwdriver in a pulled drawer) may slide on it, metres",
    )
    reset_settle_steps: int = Field(30, ge=0, description="physics steps that let a fresh scene come to rest")
    particle_settle_steps: int = Field(
        600,
        ge=0,
        description="at most this many extra steps after an action until a released body and the particles are at rest",
    )
    resync: bool | None = Field(
        None,
        description="re-register bodies from observed poses between steps; default (unset): on when a "
        "[[perception]] source is configured. The paper's behaviour is false (its sync is simulator-state "
        "progression, not re-registration)",
    )
    resync_position: float = Field(
        0.005, gt=0, description="an observation farther than this from the twin's body moves it, metres"
    )
    resync_rotation_deg: float = Field(
        3.0,
        gt=0,
        description="an observation turned farther than this from the twin's body moves it, degrees",
    )
    resync_window: int = Field(
        3,
        ge=1,
        le=50,
        description="observations of a body (the latest frames) that must agree before it moves",
    )
    resync_frames: int = Field(
        5,
        ge=1,
        le=100,
        description="frames of every source a resync waits for (more than the window: a body missed in one frame "
        "still has its window)",
    )
    resync_agreement: float = Field(
        0.005, gt=0, description="every observation in the window within this of their median, metres"
    )
    resync_agreement_deg: float = Field(
        3.0,
        gt=0,
        description="every observation in the window within this of their mean orientation, degrees",
    )
    resync_min_confidence: float = Field(
        0.5, ge=0, le=1, description="observations less confident than this are ignored"
    )
    resync_max_correction: float = Field(
        0.10,
        gt=0,
        description="safety bound: a correction farther than this halts the episode instead (metres); with "
        "re-sync on, the executor's object divergence monitor uses it too",
    )
    resync_max_correction_deg: float = Field(
        45.0, gt=0, le=180, description="safety bound on a correction's rotation, degrees (past it: halt)"
    )
    resync_take_tipped: bool = Field(
        True,
        description="a body the robot touched since the last re-registration (held, or in contact in the gate's "
        "physics or the executor's measurement) seen past the safety bound was knocked over by the robot: take it "
        "where seen and go back to the stage that grasps it; false: it halts like any other (before issue 30)",
    )
    resync_liquid: bool = Field(
        True,
        description="set a container's liquid to what a perception source weighs (services/twin/liquid.py), "
        "moving the twin's particles; false: the twin's water is its own simulation only (before issue 30)",
    )
    resync_liquid_share: float = Field(
        0.02,
        gt=0,
        le=1,
        description="a container's weighed share of the liquid farther than this from the twin's sets it (0.02 of "
        "120 particles: 2.4); the completion check corrects any whole particle",
    )
    resync_wait_s: float = Field(
        0.6,
        ge=0,
        le=10,
        description="how long a resync waits for a window of fresh frames from every source it has heard",
    )
    resync_settle_steps: int = Field(
        20, ge=0, description="physics steps after moving bodies (an observed pose a little inside another)"
    )
