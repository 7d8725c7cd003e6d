"""``[control]`` (REST API, store) and ``[planner]`` (proposal sampling and the Appendix A schedules)."""

from __future__ import annotations

import importlib.util
import math
from typing import Literal

from pydantic import Field, field_validator, model_validator

from shared.cameras import WRIST_VIEW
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
    plan_ahead: bool = Field(
        True,
        description="plan step k+1 (filter, renders, decision) from step k's validated state while the robot executes "
        "step k; step k+1 validates only once step k executed as validated, and is discarded when it did not. "
        "Decisions are the serial loop's; only the wall time differs (false: the paper's serial loop)",
    )
    confirm_completion: bool = Field(
        True,
        description="after the evaluators signal the task complete and the robot executed that step, re-register "
        "from perception (with [twin] resync) and ask the evaluators once more, on fresh views of the state reached "
        "and with no candidates, only whether the task is complete; a refusal goes on in the stage they name as "
        "unfinished (N, R, theta and the prior reset as on a stage transition). False: the paper's loop, the "
        "episode ends on the signal",
    )
    stage_regression: bool = Field(
        True,
        description="from the second stage on, the evaluators are asked whether an earlier stage's result no longer "
        "holds (a held object dropped, a placed one knocked off: the v3 templates' back_to_stage); when most of them "
        "name one, nothing moves and the loop goes back to it, N, R, theta and the prior reset as on a stage "
        "transition (the step counts toward the budget). False: the paper's loop, stages only advance",
    )
    max_cost_usd: float | None = Field(
        None,
        gt=0,
        description="per-episode budget of the evaluators' cost (their price tables): once the recorded steps "
        "reach it, the episode ends failed, naming it, before planning another step (the step that crossed it is "
        "kept whole: a budget is passed by at most one step's cost); unset: no budget",
    )
    rerun: str = Field(
        "off",
        description='live Rerun recording of every episode (services/control/recording.py): "off", "spawn" (the '
        "Rerun viewer on this machine), or a FILE.rrd ({episode} in it is the episode id; without it, -<id> is added "
        "before the suffix); needs rerun-sdk (the bench extra)",
    )

    @field_validator("rerun")
    @classmethod
    def _rerun(cls, value: str) -> str:
        if value not in ("off", "spawn") and not value.endswith(".rrd"):
            raise ValueError(f'expected "off", "spawn" or a file name ending in .rrd, got {value!r}')
        if value != "off" and importlib.util.find_spec("rerun") is None:
            raise ValueError("needs rerun-sdk, which is not installed (./deploy/install.sh installs it)")
        return value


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
    prior: Literal["best_gradient", "score_weighted", "softmax"] = Field(
        "best_gradient",
        description="the directional prior's axis: best_gradient (project's: the best direction turned toward the "
        "score gradient), score_weighted (the paper's text: the directions weighted by their scores S_j) or softmax "
        "(the directions weighted by exp((S_j - max S) / prior_temperature): ties and differences within the "
        "answers' resolution average, a clear winner leads)",
    )
    prior_temperature: float = Field(
        0.5,
        gt=0,
        le=10,
        description="softmax prior: the score difference (points of S_j) that weighs a direction e times less; 0.5 "
        "is about one integer step of the heaviest criterion (task alignment, weight 0.35) plus the rounding of one "
        "more",
    )
    barren_reset: bool = Field(
        True,
        description="project's: a step with nothing feasible restarts the stage's schedule (t' = 0); false: t' "
        "advances as on any step (the paper has no such rule). Either way that step leaves no guidance: the next "
        "samples unguided",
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
    infeasible_penalty: bool = Field(
        True,
        description="project's: the proposals the twin's filter dropped count in the next prior's score gradient as "
        "the step's worst (one point below the lowest score), so guidance turns away from directions the twin found "
        "blocked (a wall ahead) before its cap lies wholly in them; false: the paper's text, only the feasible "
        "candidates' S_j weight directions (with prior = score_weighted nothing is added either way)",
    )
    max_holds: int = Field(
        3, ge=1, description="consecutive held steps after which the best candidate proceeds anyway"
    )
    max_steps: int | None = Field(
        None,
        ge=1,
        description="a ceiling on every task's step budget; unset: each task's own max_steps (its file's, 40 if it "
        "sets none) is the step at which an episode gives up",
    )
    pivot_iterations: int = Field(
        3, ge=1, le=10, description="PIVOT-style baseline: pick-refit-resample rounds per step"
    )
    pivot_min_std: float = Field(
        0.01, gt=0, description="PIVOT-style baseline: floor on the refit Gaussian's spread, m"
    )
    max_barren_steps: int = Field(
        6,
        ge=0,
        description="project's: consecutive steps with nothing feasible (or nothing usable decided) after which the "
        "episode gives up; 0: never (the paper: an episode ends by success, a halt or the step budget)",
    )
    max_outage_s: float = Field(
        120.0,
        gt=0,
        description="how long the loop waits, the robot still, for evaluators (or fusion) that answer nothing to "
        "come back; steps of an outage count toward neither the barren budget nor the step budget",
    )
    barren_backoff_s: float = Field(
        0.5,
        ge=0,
        description="during an outage (a step no evaluator or fusion answered) wait this many seconds times the "
        "outage's step count before the next (cap 5 s); a step with nothing feasible does not wait",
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


class PolicyCamera(ConfigModel):
    """One image of a policy's observation: a render view of the twin's state (no candidates drawn) at a size."""

    key: str = Field(
        min_length=1,
        description="the observation key (openpi: e.g. 'observation/exterior_image_1_left', dots nest: "
        "'images.cam_high'; OpenVLA: 'image', OpenVLA-OFT: 'full_image', 'wrist_image')",
    )
    view: int = Field(
        ge=0,
        description='a render view id of [render] views_file, or "wrist" (0): the flange camera of [render.wrist] '
        "(a real camera: later)",
    )
    width: int = Field(224, ge=32, le=4096)
    height: int = Field(224, ge=32, le=4096)
    layout: Literal["hwc", "chw"] = Field(
        "hwc", description="uint8 array layout: hwc (DROID, LIBERO, OpenVLA) or chw (ALOHA)"
    )

    @field_validator("view", mode="before")
    @classmethod
    def _wrist(cls, value: object) -> object:
        """``view = "wrist"``: the render farm's view 0 (shared.cameras.WRIST_VIEW), as openpi's UR5 example asks
        for a base and a wrist image."""
        return WRIST_VIEW if value == "wrist" else value


StateField = Literal["joints", "tcp", "gripper"]


class PolicyConfig(ConfigModel):
    """An external VLA policy server, run as the episode variant ``policy:<name>`` (docs/policies.md).

    Its actions become TCP targets that the twin filters and validates and the executor executes under a grant,
    exactly like AntiGrounding's segments; what the filter or the gate refuses is the policy's failed step.
    """

    name: str = Field(pattern=r"^[a-z0-9][a-z0-9_-]{0,47}$", description="the variant is policy:<name>")
    provider: Literal["openpi", "openvla"] = Field(
        description="openpi: the websocket policy server of openpi (pi0, pi0-FAST, pi0.5); openvla: POST /act "
        "of OpenVLA's or OpenVLA-OFT's deploy.py"
    )
    url: str | None = Field(
        None, description="ws://host:port (openpi) or http://host:port/act (openvla); or host and port"
    )
    host: str | None = Field(None, description="with port, instead of url")
    port: int | None = Field(None, ge=1, le=65535)
    api_key_env: str | None = Field(
        None,
        description="environment variable holding an API key, sent as 'Authorization: Api-Key <key>' (openpi) or "
        "'Authorization: Bearer <key>' (openvla); never logged or stored",
    )
    timeout_s: float = Field(30.0, gt=0, description="deadline of one inference (and of connecting)")
    cameras: list[PolicyCamera] = Field(default_factory=list, description="images of the observation")
    state: dict[str, list[StateField]] = Field(
        default_factory=dict,
        description="observation key -> what it holds, concatenated as float32: joints (6, rad), tcp (position m "
        "and axis-angle rad in the robot base frame, 6), gripper (0 open .. 1 closed, 1)",
    )
    prompt_key: str = Field("prompt", min_length=1, description="openpi: the instruction's key")
    unnorm_key: str | None = Field(None, description="openvla: the dataset statistics un-normalising actions")
    extra: dict[str, str | int | float | bool] = Field(
        default_factory=dict, description="further fixed observation entries a server expects"
    )
    action: Literal["ee_delta", "joint_position", "joint_velocity"] = Field(
        description="what an action's first dimensions are: ee_delta (dx dy dz m, then a rotation, in the robot "
        "base frame), joint_position (6 rad), joint_velocity (6 rad/s, times control_dt_s)"
    )
    rotation: Literal["none", "rpy", "axis_angle"] = Field(
        "rpy",
        description="ee_delta: dimensions 3-5 as roll-pitch-yaw or axis-angle deltas; none: position only",
    )
    translation_scale: float = Field(1.0, gt=0, description="ee_delta: metres per unit of dx dy dz")
    rotation_scale: float = Field(1.0, gt=0, description="ee_delta: radians per unit of the rotation delta")
    control_dt_s: float = Field(0.1, gt=0, description="joint_velocity: seconds one action lasts")
    gripper_index: int | None = Field(
        None, ge=0, description="the action dimension that commands the gripper (None: the policy never does)"
    )
    gripper_threshold: float = Field(0.5, description="the gripper value that separates open from closed")
    gripper_closed_when: Literal["above", "below"] = Field(
        "above", description="closed above the threshold (pi0 DROID), or below it (OpenVLA Bridge: 1 = open)"
    )
    action_dim: int | None = Field(
        None, ge=1, description="the expected action width; a chunk of another width fails the step"
    )
    chunk: int = Field(5, ge=1, le=256, description="actions executed from each chunk before asking again")
    max_actions: int = Field(
        200, ge=1, description="executed and refused actions before the episode gives up"
    )
    max_failures: int = Field(
        6, ge=1, description="consecutive refused or failed actions before the episode gives up"
    )

    @model_validator(mode="after")
    def _reachable(self) -> PolicyConfig:
        if self.url is None and (self.host is None or self.port is None):
            raise ValueError(f"policy {self.name}: set url, or host and port")
        if self.url is not None and self.host is not None:
            raise ValueError(f"policy {self.name}: set url or host, not both")
        schemes = ("ws://", "wss://") if self.provider == "openpi" else ("http://", "https://")
        if self.url is not None and not self.url.startswith(schemes):
            raise ValueError(f"policy {self.name}: url {self.url!r} must start with {' or '.join(schemes)}")
        minimum = self.motion_dims
        if self.action_dim is not None and self.action_dim < minimum:
            raise ValueError(
                f"policy {self.name}: a {self.action} action needs at least {minimum} dimensions"
            )
        if self.gripper_index is not None and self.gripper_index < minimum:
            raise ValueError(
                f"policy {self.name}: gripper_index {self.gripper_index} overlaps the {self.action} dimensions "
                f"0..{minimum - 1}"
            )
        return self

    @property
    def endpoint(self) -> str:
        """Where the server listens: ws://host:port for openpi, http://host:port/act for openvla."""
        if self.url is not None:
            return self.url
        if self.provider == "openpi":
            return f"ws://{self.host}:{self.port}"
        return f"http://{self.host}:{self.port}/act"

    @property
    def motion_dims(self) -> int:
        """The action dimensions that move the arm: dx dy dz (and a rotation), or six joints."""
        return 3 if self.action == "ee_delta" and self.rotation == "none" else 6

    @property
    def min_action_dim(self) -> int:
        return max(self.motion_dims, (self.gripper_index or 0) + 1)
