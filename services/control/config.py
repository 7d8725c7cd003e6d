"""``[control]`` (REST API, store) and ``[planner]`` (proposal sampling and the Appendix A schedules)."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, model_validator

from shared.config import ConfigModel


class ControlConfig(ConfigModel):
    instance: str = Field("main", description="instance name in the control keys")
    host: str = Field("127.0.0.1", description="REST API bind address")
    port: int = Field(8080, ge=0, le=65535, description="REST API port (0: any free port)")
    twin_timeout_s: float = Field(30.0, gt=0, description="deadline of twin reset/filter/validate requests")
    executor_timeout_s: float = Field(120.0, gt=0, description="deadline of one executed segment")
    max_episodes: int = Field(1, ge=1, description="episodes that may run at once on this cell")
    store: str = Field(
        "var/episodes.sqlite", description="episode store (SQLite), relative to the project root"
    )
    api_token_env: str = Field(
        "AG_API_TOKEN", description="environment variable holding the REST bearer token"
    )
    auth: Literal["auto", "required", "off"] = Field(
        "auto",
        description="bearer auth on the endpoints that start or stop motion; auto: required when the rtde backend is "
        "enabled, otherwise used when the token variable is set",
    )


class PlannerConfig(ConfigModel):
    """Paper Appendix A: R_t' = Rmin + (R0 - Rmin) e^(-λ_R t'), θ likewise, N anneals from N0 to Nmin."""

    r0: float = Field(0.25, gt=0, description="initial sampling radius, metres")
    r_min: float = Field(0.10, gt=0, description="final sampling radius, metres")
    lambda_r: float = Field(0.693, ge=0)
    theta0_deg: float = Field(90.0, gt=0, le=180)
    theta_min_deg: float = Field(30.0, gt=0, le=180)
    lambda_theta: float = Field(0.712, ge=0)
    n0: int = Field(8, ge=1, le=32, description="candidates at the start of a stage")
    n_min: int = Field(
        8,
        ge=1,
        le=32,
        description="candidates late in a stage (project's 8: N does not anneal; the paper: 3). A step's candidates "
        "share one evaluator round, so fewer save no round, and fewer refine far slower",
    )
    min_length: float = Field(0.01, gt=0, description="shortest sampled segment, metres")
    exploration: float = Field(
        0.1,
        ge=0,
        le=1,
        description="share of guided proposals drawn uniformly on the sphere instead (project's; the paper: 0)",
    )
    lengths: Literal["log_uniform", "uniform"] = Field(
        "log_uniform",
        description="segment lengths up to R: log_uniform (project's: every scale equally likely, so centimetre "
        "moves that finish a grasp are proposed) or uniform (the paper states only the radius)",
    )
    prior: Literal["best_gradient", "score_weighted"] = Field(
        "best_gradient",
        description="the directional prior's axis: best_gradient (project's: the best direction turned toward the "
        "score gradient) or score_weighted (the paper's text: the directions weighted by their scores S_j)",
    )
    barren_reset: bool = Field(
        True,
        description="a step with nothing feasible restarts the stage's schedule and drops guidance (project's); "
        "false: the schedule and the last guidance carry on (the paper has no such rule)",
    )
    constrained_proposals: bool = Field(
        True,
        description="project's addition: proposals respect the stage's motion constraint: along a held "
        "articulated link's joint within its range, inside a carried body's lift band, with what hangs below "
        "the TCP above the table; false: the paper's free sampling (the filter drops what violates them)",
    )
    hold_alignment: float = Field(
        4.0,
        ge=0,
        le=10,
        description="project's: a chosen candidate whose fused task alignment is below this is not executed (the "
        "evaluators judge it moves away from the stage goal; 4 is the oracle's no-progress score): the step is "
        "held and the next samples again from the same state with its scores as guidance; 0: the paper's rule, "
        "the best candidate always proceeds",
    )
    hold_shrink: float = Field(
        0.5,
        gt=0,
        le=1,
        description="project's: a held step multiplies the sampling radius by this (a trust region: every candidate "
        "overshot or missed), a step that moves divides it again, up to the schedule's R; 1: R follows only the "
        "schedule (the paper)",
    )
    hold_widen: float = Field(
        2.0,
        ge=1,
        description="project's: after held steps the cap half-angle is multiplied by this per held step (up to "
        "theta0): the last cone held no direction that advanced the stage; 1: θ follows only the schedule (the paper)",
    )
    transition_gate: bool = Field(
        True,
        description="project's: a stage transition signalled together with a grasp (or a release) that did not "
        "happen in validation is ignored, the stage goes on; false: the paper's text, the signal takes effect "
        "after the segment and its gripper action whatever the gripper caught",
    )
    rejection_penalty: bool = Field(
        True,
        description="project's: after a rejected validation the next prior counts the rejected candidate as the "
        "step's worst (one point below the lowest score), so guidance turns away from the path the gate refused; "
        "false: the paper's text, every feasible candidate's S_j weights its direction as scored",
    )
    max_holds: int = Field(
        3, ge=1, description="consecutive held steps after which the best candidate proceeds anyway"
    )
    max_steps: int = Field(80, ge=1, description="steps before an episode gives up (a task may set fewer)")
    pivot_iterations: int = Field(
        3, ge=1, le=10, description="PIVOT-style baseline: pick-refit-resample rounds per step"
    )
    pivot_min_std: float = Field(
        0.01, gt=0, description="PIVOT-style baseline: floor on the refit Gaussian's spread, m"
    )
    max_barren_steps: int = Field(
        6, ge=1, description="consecutive steps with nothing feasible/valid before giving up"
    )
    barren_backoff_s: float = Field(
        0.5,
        ge=0,
        description="after a step no evaluator answered, wait this many seconds times the barren-step count "
        "(cap 5 s); a step with nothing feasible does not wait",
    )
    sample_box_min: tuple[float, float, float] = (-0.50, -0.28, 0.705)
    sample_box_max: tuple[float, float, float] = (0.50, 0.28, 1.20)

    @model_validator(mode="after")
    def _ordered(self) -> PlannerConfig:
        if self.r_min > self.r0:
            raise ValueError("r_min must not exceed r0")
        if self.theta_min_deg > self.theta0_deg:
            raise ValueError("theta_min_deg must not exceed theta0_deg")
        if self.n_min > self.n0:
            raise ValueError("n_min must not exceed n0")
        return self

    @property
    def theta0(self) -> float:
        return math.radians(self.theta0_deg)

    @property
    def theta_min(self) -> float:
        return math.radians(self.theta_min_deg)
