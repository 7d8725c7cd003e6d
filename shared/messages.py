"""Typed messages: one request and one reply type per Zenoh key (the table is ``shared.keys``).

Conventions: positions in metres in the world frame (origin on the floor under the table centre, z up),
quaternions ``(x, y, z, w)`` as PyBullet uses them, times in milliseconds, state ``version`` is the twin's
monotonically increasing committed-state counter. Candidate ids are small positive integers unique within one
planning step; an id's colour comes from ``shared.palette`` so that it is the same in every view and prompt.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from shared.codec import Message, NDArray, shaped

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Gripper = Literal["open", "close", "none"]
Variant = Literal["full", "svt", "mvecw", "vgtg", "rcrm", "pivot"]
EpisodeStatus = Literal["pending", "running", "succeeded", "failed", "aborted", "interrupted"]


# --------------------------------------------------------------------------------------------------- common
class ErrorReply(Message):
    """Payload of every ``reply_err``: a stable ``code`` (see ``shared.errors``) and a message a person can act on."""

    code: str
    message: str


class HealthRequest(Message):
    pass


class HealthReply(Message):
    service: str
    instance: str
    state: str
    uptime_s: float
    detail: dict[str, str | int | float | bool | None] = Field(default_factory=dict)


class Pose(Message):
    position: Vec3
    orientation: Quat = (0.0, 0.0, 0.0, 1.0)


# ---------------------------------------------------------------------------------------------------- scene
class BodySpec(Message):
    """One rigid body of a scene, enough for any service to rebuild it (twin, render mirrors, oracle, sim world)."""

    name: str
    shape: Literal["box", "cylinder", "sphere"]
    # box: full extents (x, y, z); cylinder: (radius, height); sphere: (radius,)
    size: list[float]
    color: tuple[float, float, float, float] = (0.6, 0.6, 0.6, 1.0)
    mass: float = 0.0  # 0 = static fixture
    friction: float = 0.8
    pose: Pose
    graspable: bool = False
    label: str = ""  # human name used in prompts and Set-of-Mark labels

    @field_validator("size")
    @classmethod
    def _positive(cls, value: list[float]) -> list[float]:
        if not value or any(not (v > 0) for v in value):
            raise ValueError("every size component must be > 0")
        return value

    @model_validator(mode="after")
    def _size_matches_shape(self) -> BodySpec:
        expected = {"box": 3, "cylinder": 2, "sphere": 1}[self.shape]
        if len(self.size) != expected:
            raise ValueError(f"a {self.shape} needs {expected} size values, got {len(self.size)}")
        return self


class SceneSpec(Message):
    task: str
    seed: int
    bodies: list[BodySpec]
    robot_joints: list[float]  # initial joint state (6)

    @property
    def movable(self) -> list[BodySpec]:
        return [b for b in self.bodies if b.mass > 0]


class BodyState(Message):
    name: str
    position: Vec3
    orientation: Quat


class TwinState(Message):
    """A committed planning state, published on every change and mirrored by render workers and the oracle."""

    episode_id: str
    scene_id: str
    version: int
    joints: list[float]
    tcp: Pose
    gripper_closed: bool
    opening: float = 0.085  # jaw opening in metres (what the mirrors draw)
    attached: str | None = None
    grasp: Pose | None = (
        None  # object pose in the TCP frame while attached: the O_T_E of paper Eq. 6, inverted
    )
    bodies: list[BodyState]

    def body(self, name: str) -> BodyState:
        for body in self.bodies:
            if body.name == name:
                return body
        raise KeyError(name)


# --------------------------------------------------------------------------------------------------- twin
class Proposal(Message):
    """A sampled candidate: a translational target for the TCP; the twin interpolates the segment."""

    id: int = Field(ge=1)
    target: Vec3


class Segment(Message):
    id: int = Field(ge=1)
    waypoints: NDArray  # (n, 3) TCP positions
    orientations: NDArray  # (n, 4) TCP quaternions, one per waypoint

    @field_validator("waypoints")
    @classmethod
    def _waypoints(cls, value: np.ndarray) -> np.ndarray:
        return shaped(value, 3, "waypoints")

    @field_validator("orientations")
    @classmethod
    def _orientations(cls, value: np.ndarray) -> np.ndarray:
        return shaped(value, 4, "orientations")

    @model_validator(mode="after")
    def _same_length(self) -> Segment:
        if len(self.waypoints) != len(self.orientations) or len(self.waypoints) < 2:
            raise ValueError("waypoints and orientations need the same length, at least 2")
        return self

    @property
    def endpoint(self) -> np.ndarray:
        return self.waypoints[-1]


class ResetRequest(Message):
    episode_id: str = Field(min_length=1, max_length=64)
    task: str
    seed: int


class FilterRequest(Message):
    episode_id: str
    version: int
    stage: int = Field(ge=0)
    proposals: list[Proposal] = Field(min_length=1, max_length=64)
    # Apply the stage's orientation target (rigid transfer, paper Eq. 6); False is ablation AG-RCRM.
    orientation: bool = True


class FilterOutcome(Message):
    id: int
    status: Literal["ok", "prefix", "dropped"]
    reason: str  # "ok", "prefix:<reason>@<index>", "dropped:<reason>"
    segment: Segment | None = None


class FilterReply(Message):
    version: int
    outcomes: list[FilterOutcome]
    orientation_target: Quat | None = None
    elapsed_ms: float


class ValidateRequest(Message):
    episode_id: str
    version: int
    segment: Segment
    gripper: Gripper = "none"


class ValidatedSegment(Message):
    """What the executor may execute: bound to the twin's state chain by an HMAC ``token``.

    ``kind == "reset"`` grants the start of an episode (no motion; ``segment`` is None); ``"segment"`` grants exactly
    ``segment`` and ``gripper`` from ``from_version`` to ``to_version``. See ``shared.tokens``.
    """

    kind: Literal["reset", "segment"]
    cell: str
    episode_id: str
    scene_id: str
    from_version: int
    to_version: int
    segment: Segment | None = None
    gripper: Gripper = "none"
    state_digest: str  # digest of the twin state committed by this grant (the divergence monitor's reference)
    nonce: str
    issued_at: float
    token: str = ""


class ResetReply(Message):
    scene: SceneSpec
    state: TwinState
    grant: ValidatedSegment


class ValidateReply(Message):
    ok: bool
    reason: str
    state: (
        TwinState  # the committed state after success, the unchanged pre-validation state after a rejection
    )
    validated: ValidatedSegment | None = None
    grasped: str | None = None
    released: str | None = None
    task_success: bool = False  # the task's predicate on the twin's committed state (the world may disagree)
    elapsed_ms: float


class SceneRequest(Message):
    pass


class SceneReply(Message):
    scene: SceneSpec | None
    state: TwinState | None


# -------------------------------------------------------------------------------------------------- render
class RenderRequest(Message):
    episode_id: str
    version: int
    views: list[int] = Field(min_length=1)
    segments: list[Segment]
    width: int = Field(default=640, ge=32, le=4096)
    height: int = Field(default=480, ge=32, le=4096)
    marks: bool = False  # Set-of-Mark labels on task-relevant objects
    axes: list[str] = Field(default_factory=list)  # bodies whose RGB axis triads are drawn


class ViewImage(Message):
    view: int
    png: bytes
    width: int
    height: int


class RenderReply(Message):
    version: int
    worker: str
    images: list[ViewImage]
    elapsed_ms: float


# ----------------------------------------------------------------------------------------------- evaluator
class StageInfo(Message):
    index: int
    count: int
    name: str
    description: str


class TaskContext(Message):
    task: str
    instruction: str
    stage: StageInfo


class AssessRequest(Message):
    """One question to one evaluator.

    ``kind == "view"``: a single view (used to rank views, Eq. 1); ``images`` holds that view's PNG.
    ``kind == "assess"``: the active views concatenated horizontally; ``images`` holds the one layout PNG and
    ``views`` names the views left to right. ``prompt`` selects the structured four-criterion assessment, the
    holistic single score (AG-SVT) or PIVOT-style selection.
    """

    episode_id: str
    step: int
    version: int
    kind: Literal["view", "assess"]
    prompt: Literal["structured", "holistic", "pivot"] = "structured"
    task: TaskContext
    segments: list[Segment] = Field(min_length=1)
    views: list[int] = Field(min_length=1)
    images: list[bytes] = Field(min_length=1)
    seed: int = 0


class CandidateScores(Message):
    id: int
    safety: float = Field(ge=1, le=10)
    alignment: float = Field(ge=1, le=10)
    efficiency: float = Field(ge=1, le=10)
    plausibility: float = Field(ge=1, le=10)

    def as_vector(self) -> np.ndarray:
        return np.array([self.safety, self.alignment, self.efficiency, self.plausibility])


class ViewAssessment(Message):
    view: int
    valid: bool
    reason: str = ""
    clarity: float = Field(default=0.0, ge=0, le=10)  # q_v
    scores: list[CandidateScores] = Field(default_factory=list)
    picks: list[int] = Field(default_factory=list)  # PIVOT-style prompt: best ids, best first


class Signals(Message):
    gripper: Gripper = "none"
    stage_transition: bool = False
    task_complete: bool = False


class Usage(Message):
    calls: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost_usd: float = 0.0


class AssessReply(Message):
    evaluator: str
    provider: str
    kind: Literal["view", "assess"]
    views: list[ViewAssessment]
    signals: Signals | None = None
    usage: Usage = Field(default_factory=Usage)
    latency_ms: float
    template_version: str
    raw: list[str] = Field(default_factory=list)
    cached: bool = False


# -------------------------------------------------------------------------------------------------- fusion
class DecideRequest(Message):
    episode_id: str
    step: int
    version: int
    variant: Variant = "full"
    task: TaskContext
    segments: list[Segment] = Field(min_length=1)
    evaluators: list[str] = Field(min_length=1)
    active_views: list[int] = Field(
        default_factory=list
    )  # last step's active views (empty: the configured start)
    axes: list[str] = Field(
        default_factory=list
    )  # bodies whose axis triads the renders show (orientation stages)
    seed: int = 0


class CandidateScore(Message):
    id: int
    score: float  # S_j (Eq. 3)


class ViewScore(Message):
    view: int
    rank_score: float | None = None  # s_v (Eq. 1); None when the view was not scored this step
    clarity: float | None = None  # q_v
    sigma: float | None = None  # sigma_v (Eq. 5)
    alpha: float | None = None  # alpha_v (Eq. 5), only for active views
    active: bool = False


class EvaluatorOutcome(Message):
    evaluator: str
    ok: bool
    reason: str = ""
    calls: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost_usd: float = 0.0
    latency_ms: float = 0.0


class DecideReply(Message):
    chosen: int | None
    scores: list[CandidateScore]
    views: list[ViewScore]
    active_views: list[int]
    replacements: list[tuple[int, int]] = Field(default_factory=list)  # (replaced, by)
    signals: Signals
    evaluators: list[EvaluatorOutcome]
    assessments: list[AssessReply] = Field(default_factory=list)
    images: list[ViewImage] = Field(
        default_factory=list
    )  # the active views as rendered, and the layout (view 0)
    timings_ms: dict[str, float] = Field(default_factory=dict)
    reason: str = ""


# ------------------------------------------------------------------------------------------------ executor
class BeginRequest(Message):
    grant: ValidatedSegment
    scene: SceneSpec
    backend: str | None = None


class BeginReply(Message):
    backend: str
    tcp: Pose


class ExecuteRequest(Message):
    validated: ValidatedSegment
    predicted: TwinState  # the twin's committed post-state: what the divergence monitor compares against


class Divergence(Message):
    tcp_m: float
    tcp_rad: float = 0.0  # angle between the executed and the predicted TCP orientation
    objects_m: float = 0.0
    worst_object: str | None = None


class ExecuteReply(Message):
    ok: bool
    reason: str = ""
    backend: str
    tcp: Pose
    divergence: Divergence
    task_success: bool | None = None  # judged in the world (sim backend); None where it cannot be judged
    task_detail: str = ""  # why the world's success predicate holds or not
    elapsed_ms: float


class AbortRequest(Message):
    episode_id: str
    reason: str


class AbortReply(Message):
    stopped: bool
    detail: str = ""


# ------------------------------------------------------------------------------------------------- control
class EpisodeEvent(Message):
    episode_id: str
    seq: int
    kind: str
    step: int | None = None
    time: float
    data: dict[str, Any] = Field(default_factory=dict)
