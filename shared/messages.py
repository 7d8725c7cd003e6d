"""Typed messages: one request and one reply type per Zenoh key (the table is ``shared.keys``).

Conventions: positions in metres in the world frame (origin on the floor under the table centre, z up),
quaternions ``(x, y, z, w)`` as PyBullet uses them, times in milliseconds, state ``version`` is the twin's
monotonically increasing committed-state counter. Candidate ids are small positive integers unique within one
planning step; an id's colour comes from ``shared.palette`` so that it is the same in every view and prompt.
"""

from __future__ import annotations

from typing import Any, Literal, get_args

import numpy as np
from pydantic import Field, field_validator, model_validator

from shared.codec import Message, NDArray, shaped
from shared.errors import MessageError
from shared.inset import InsetSpec

# The scene model (shared/scene.py), re-exported: the wire messages carry it, and its users import it from here.
from shared.scene import MAX_PARTS as MAX_PARTS
from shared.scene import SIZE_COUNT as SIZE_COUNT
from shared.scene import BodySpec as BodySpec
from shared.scene import BodyState as BodyState
from shared.scene import JointSpec as JointSpec
from shared.scene import MarkerSpec as MarkerSpec
from shared.scene import MeshSpec as MeshSpec
from shared.scene import ParticleSpec as ParticleSpec
from shared.scene import PartSpec as PartSpec
from shared.scene import Pose as Pose
from shared.scene import Quat as Quat
from shared.scene import SceneSpec as SceneSpec
from shared.scene import Shape as Shape
from shared.scene import TwinState as TwinState
from shared.scene import Vec3 as Vec3

# The variants and prompt kinds (shared/variants.py), re-exported: requests name them.
from shared.variants import POLICY_NAME as POLICY_NAME
from shared.variants import POLICY_PREFIX as POLICY_PREFIX
from shared.variants import PROMPT_KINDS as PROMPT_KINDS
from shared.variants import VARIANTS as VARIANTS
from shared.variants import MethodVariant as MethodVariant
from shared.variants import PromptKind as PromptKind
from shared.variants import Variant as Variant
from shared.variants import policy_name as policy_name
from shared.variants import prompt_for as prompt_for

Gripper = Literal["open", "close", "none"]
# The four criteria in the paper's order (``CandidateScores`` fields), and the paper's weights in that order (§III-B).
CRITERIA = ("safety", "alignment", "efficiency", "plausibility")
PAPER_WEIGHTS = (0.25, 0.35, 0.20, 0.20)


def check_weights(weights: tuple[float, ...] | list[float] | np.ndarray) -> np.ndarray:  # config and fusion
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (4,) or np.any(w < 0) or not np.isclose(w.sum(), 1.0):
        raise ValueError(f"criterion weights must be 4 non-negative numbers summing to 1, got {list(w)}")
    return w


# "completed": the evaluators declared the task done and only the twin's simulation says it is (dry run, the real
# robot): it awaits a person's verdict, which makes it succeeded or failed.
EpisodeStatus = Literal["pending", "running", "completed", "succeeded", "failed", "aborted", "interrupted"]
# Who judged an episode's outcome: the simulated world, only the twin's simulation, or a person.
JudgedBy = Literal["world", "twin", "operator"]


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


# --------------------------------------------------------------------------------------------------- twin
class Proposal(Message):
    """A sampled candidate: a translational target for the TCP; the twin interpolates the segment.

    ``orientation``: the TCP orientation to reach at the target (SLERPed along the segment, within the twin's
    per-segment turn limit); it replaces the stage's orientation target. The planner leaves it None; a policy's
    action that turns the tool (``[[policies]]``) sets it.
    """

    id: int = Field(ge=1)
    target: Vec3
    orientation: Quat | None = None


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


# The orientation relationship of an orientation-sensitive stage (paper §III-C, Fig. 4): the evaluator judges it
# from the object axes drawn in the views, the twin converts it into the held object's target W_R_O* and, by the
# rigid transfer of Eq. 4, into the end-effector's W_R_E*. ``align``: a horizontal axis of the held object points
# the way a horizontal axis of the stage's reference body points (a turn about the vertical); ``tilt``: the held
# object's z axis tilted from upright toward the reference (a cup over a bowl).
RelationKind = Literal["align", "tilt"]
RELATION_KINDS: tuple[str, ...] = get_args(RelationKind)
Axis = Literal["+x", "-x", "+y", "-y"]
AXES: tuple[str, ...] = get_args(Axis)
AXIS_ANGLE_DEG = {
    "+x": 0.0,
    "+y": 90.0,
    "-x": 180.0,
    "-y": 270.0,
}  # each axis's angle about its body's z axis


class OrientationRelation(Message):
    """One judged orientation relationship, in the answer's small vocabulary (see ``RelationKind``).

    ``align``: ``object_axis`` of the held object is to point the way ``target_axis`` of the reference body
    points (both horizontal axes of the bodies' own frames, as the drawn triads show them). ``tilt``: the held
    object's z axis is to be tilted ``tilt_deg`` from upright toward the reference body.
    """

    kind: RelationKind
    object_axis: Axis | None = None
    target_axis: Axis | None = None
    tilt_deg: float | None = Field(None, ge=0, le=180)

    @model_validator(mode="after")
    def _complete(self) -> OrientationRelation:
        if self.kind == "align" and (
            self.object_axis is None or self.target_axis is None or self.tilt_deg is not None
        ):
            raise ValueError("an align relation names object_axis and target_axis, and no tilt_deg")
        if self.kind == "tilt" and (
            self.tilt_deg is None or self.object_axis is not None or self.target_axis is not None
        ):
            raise ValueError("a tilt relation gives tilt_deg, and no axes")
        return self

    @property
    def yaw_offset_deg(self) -> float:
        """align: the held object's yaw relative to the reference's, in [0, 360): what the relation means."""
        if self.object_axis is None or self.target_axis is None:
            raise MessageError("only an align relation has a yaw offset")
        return (AXIS_ANGLE_DEG[self.target_axis] - AXIS_ANGLE_DEG[self.object_axis]) % 360.0

    def describe(self) -> str:
        if self.kind == "tilt":
            return f"tilt {self.tilt_deg:g} deg toward the reference"
        return f"object {self.object_axis} along reference {self.target_axis}"


class FilterRequest(Message):
    episode_id: str
    version: int
    stage: int = Field(ge=0)
    proposals: list[Proposal] = Field(min_length=1, max_length=64)
    # The orientation-sensitive rigid transfer of a held object (paper Eq. 4): on, the stage's judged ``relation``
    # becomes the end-effector's orientation target; off is ablation AG-RCRM, the end-effector keeps its current
    # orientation while it carries. The grasp's alignment convention applies either way.
    rigid_transfer: bool = True
    # The relation the evaluators judged for this stage (the last decision's), None before they judged one.
    relation: OrientationRelation | None = None


class FilterOutcome(Message):
    id: int
    status: Literal["ok", "prefix", "dropped"]
    reason: str  # "ok", "prefix:<reason>@<index>", "dropped:<reason>"
    segment: Segment | None = None


class FilterReply(Message):
    version: int
    outcomes: list[FilterOutcome]
    orientation_target: Quat | None = None  # the TCP's target (W_R_E*, Eq. 4, a grasp's alignment) SLERPed to
    elapsed_ms: float


class ValidateRequest(Message):
    episode_id: str
    version: int
    segment: Segment
    gripper: Gripper = "none"


class ValidatedSegment(Message):
    """What the executor may execute: bound to the twin's state chain by an HMAC ``token``.

    ``kind == "reset"`` grants the start of an episode (no motion; ``segment`` is None); ``"segment"`` grants exactly
    ``segment`` and ``gripper`` from ``from_version`` to ``to_version``; ``"resync"`` (no motion) tells the executor
    that the twin re-registered bodies from observations between steps: its version moves on, every grant for the
    old version is void. See ``shared.tokens``.
    """

    kind: Literal["reset", "segment", "resync"]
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


class RollbackRequest(Message):
    """Return the twin to the state before its last committed segment, because the robot did not execute it."""

    episode_id: str
    from_version: int  # the version that segment committed (the twin must be there)
    to_version: int  # the version before it
    reason: str = ""


class RollbackReply(Message):
    state: TwinState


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
    # Bodies whose RGB axis triads are drawn. Only the bodies' own axes: a target orientation is never drawn (it
    # would hand the evaluator the relation it is asked to judge).
    axes: list[str] = Field(default_factory=list)
    inset: InsetSpec | None = None  # the detail inset around the gripper (shared/inset.py); None: none drawn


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
    # The orientation relationship this stage asks the evaluator to judge (None: the stage needs none), between
    # the held object and the stage's reference body, by their labels.
    relation: RelationKind | None = None
    object_label: str = ""
    reference_label: str = ""


class Mark(Message):
    """One Set-of-Mark number drawn in the views and the object it marks."""

    number: int = Field(ge=1)
    label: str


class TaskContext(Message):
    task: str
    instruction: str
    stage: StageInfo
    marks: list[Mark] = Field(default_factory=list)  # the Set-of-Mark numbers drawn (empty: none drawn)
    # Every stage in order, (name, description): what a completion check names an unfinished stage from (else empty).
    stages: list[tuple[str, str]] = Field(default_factory=list)


class AssessRequest(Message):
    """One question to one evaluator.

    ``kind == "view"``: a single view (used to rank views, Eq. 1); ``images`` holds that view's PNG.
    ``kind == "assess"``: the active views concatenated horizontally; ``images`` holds the one layout PNG and
    ``views`` names the views left to right. ``prompt`` selects the structured four-criterion assessment, the
    holistic single score (AG-SVT) or PIVOT-style selection.
    ``kind == "confirm"``: the completion check (``[control] confirm_completion``): the active views without
    candidates (``segments`` empty) in one layout; the answer is ``AssessReply.completion``.
    """

    episode_id: str
    step: int
    version: int
    kind: Literal["view", "assess", "confirm"]
    prompt: PromptKind = "structured"
    task: TaskContext
    segments: list[Segment] = Field(default_factory=list)
    views: list[int] = Field(min_length=1)
    # Empty when fusion runs with rendering off ([fusion] render = false): only the oracle answers without images.
    images: list[bytes] = Field(default_factory=list)
    seed: int = 0
    # The most detail insets a view carries where they help (shared/inset.py), 0: none drawn; the prompt says so.
    insets: int = Field(0, ge=0, le=3)

    @model_validator(mode="after")
    def _candidates(self) -> AssessRequest:
        if self.kind == "confirm":
            if self.segments:
                raise ValueError("segments: a 'confirm' question draws no candidates, got some")
            if not self.task.stages:
                raise ValueError("task.stages: a 'confirm' question names the task's stages, got none")
        elif not self.segments:
            raise ValueError(f"segments: a {self.kind!r} question needs at least one candidate")
        return self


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
    # The stage's orientation relationship as judged in this view (orientation-sensitive stages only).
    relation: OrientationRelation | None = None


class Signals(Message):
    gripper: Gripper = "none"
    stage_transition: bool = False
    task_complete: bool = False
    regress_to: int | None = Field(None, ge=0)  # an earlier stage (index) whose result no longer holds


class Completion(Message):
    """A completion check's answer: complete, or the first stage (``TaskContext.stages`` index) shown undone."""

    complete: bool
    unfinished_stage: int | None = Field(None, ge=0)
    reason: str = Field("", max_length=1000)


class Usage(Message):
    calls: int = 0  # model calls answered by the provider (re-asks included, HTTP retries and cache hits not)
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost_usd: float = 0.0
    cached_calls: int = 0  # calls answered from the response cache (no tokens or cost spent)
    retries: int = 0  # HTTP attempts repeated after a retryable failure
    reasks: int = 0  # follow-up asks: a reply cut off at max_tokens, or one that failed validation


class AssessReply(Message):
    evaluator: str
    provider: str
    kind: Literal["view", "assess", "confirm"]
    views: list[ViewAssessment]
    signals: Signals | None = None
    completion: Completion | None = None  # the answer to a "confirm" question (None: none usable)
    usage: Usage = Field(default_factory=Usage)
    latency_ms: float
    template_version: str
    raw: list[str] = Field(default_factory=list)
    cached: bool = False
    model: str = ""  # the provider's model name ("" for the oracle)
    reason: str = ""  # what went wrong outside the views (e.g. why ``signals`` is missing)
    # The quirks the VLM client switched from the configured ones when it asked ("max_tokens_field=..."): the
    # server refused what they sent (services/evaluator/adapt.py). Replay asks with the same (the cache records it).
    adapted: list[str] = Field(default_factory=list)
    # The oracle only, on the assessment round: its privileged true criteria per candidate (before perception and
    # rounding), stored with the step so that a study can say how good each pick was (services/cli/mechanisms.py).
    # No decision reads it: fusion fuses ``views``; a VLM's reply leaves it empty.
    truth: list[CandidateScores] = Field(default_factory=list)


# -------------------------------------------------------------------------------------------------- fusion
class DecideRequest(Message):
    episode_id: str
    step: int
    version: int
    variant: Variant = "full"
    task: TaskContext
    segments: list[Segment] = Field(min_length=1)
    evaluators: list[str] = Field(min_length=1)
    # Last step's active views (empty: the configured start).
    active_views: list[int] = Field(default_factory=list)
    # Bodies whose axis triads the renders show (orientation-sensitive stages): their own axes only.
    axes: list[str] = Field(default_factory=list)
    # Last step's view ranks s_v: the order in which the lazy policy tries unused views.
    view_prior: list[tuple[int, float]] = Field(default_factory=list)
    seed: int = 0


class CandidateScore(Message):
    id: int
    score: float  # S_j (Eq. 3)
    # The fused per-criterion scores (safety, alignment, efficiency, plausibility): Eq. 3 before the criterion
    # weights, sum_v alpha_v mean_m s_{m,v,j,k}. None where the decision had none (PIVOT-style picks).
    criteria: tuple[float, float, float, float] | None = None


class ViewScore(Message):
    view: int
    rank_score: float | None = None  # s_v (Eq. 1); None when the view was not scored this step
    clarity: float | None = None  # q_v
    sigma: float | None = None  # sigma_v (Eq. 7)
    alpha: float | None = None  # alpha_v (Eq. 2), only for active views
    active: bool = False


class EvaluatorOutcome(Message):
    evaluator: str
    ok: bool
    reason: str = ""
    answered: bool = False  # at least one reply came back this step (none: an outage, not an opinion)
    calls: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost_usd: float = 0.0
    latency_ms: float = 0.0
    # The quirks the evaluator's client switched to ask this step's questions (AssessReply.adapted).
    adapted: list[str] = Field(default_factory=list)


# ViewImage.view of the assessment layout (the active views side by side) in DecideReply.images
LAYOUT_VIEW = 0


class DecideReply(Message):
    chosen: int | None
    scores: list[CandidateScore]
    views: list[ViewScore]
    active_views: list[int]
    replacements: list[tuple[int, int]] = Field(default_factory=list)  # (replaced, by)
    signals: Signals
    # The stage's orientation relationship, fused over the active views' answers (α-weighted), None when the
    # stage asks none or no valid answer gave one.
    relation: OrientationRelation | None = None
    evaluators: list[EvaluatorOutcome]
    assessments: list[AssessReply] = Field(default_factory=list)
    # the active views as rendered, and the layout (view 0)
    images: list[ViewImage] = Field(default_factory=list)
    timings_ms: dict[str, float] = Field(default_factory=dict)
    reason: str = ""
    # Speculative assessment ([fusion] speculate, speculate_sets): "hit" (the set Eq. 1's replacement kept was one
    # of those asked in the ranking round: that answer is the decision's), "miss" (asked again for the kept set),
    # "off". ``rounds``: the evaluator rounds on the step's critical path; ``speculative_calls``: calls spent on
    # speculated sets whose answer was not used; ``speculated_sets``: the sets asked speculatively.
    speculation: Literal["hit", "miss", "off"] = "off"
    rounds: int = 0
    speculative_calls: int = 0
    speculated_sets: int = 0


class ConfirmRequest(Message):
    """The completion check (``[control] confirm_completion``; services/control/completion.py): the active views of
    ``version`` without candidates, one question to every evaluator: is the task complete."""

    episode_id: str
    step: int
    version: int
    task: TaskContext  # with ``stages``: what an unfinished stage is named from
    evaluators: list[str] = Field(min_length=1)
    active_views: list[int] = Field(default_factory=list)  # empty: the configured start
    seed: int = 0


class ConfirmReply(Message):
    """``confirmed``: more than half of those that answered say complete (None: no usable answer);
    ``unfinished_stage``: the refusers' most named stage (ties: the earliest; None: none named)."""

    confirmed: bool | None
    unfinished_stage: int | None = None
    answers: dict[str, Completion] = Field(default_factory=dict)  # evaluator -> its usable answer
    evaluators: list[EvaluatorOutcome] = Field(default_factory=list)
    views: list[int] = Field(default_factory=list)
    images: list[ViewImage] = Field(default_factory=list)  # the layout the evaluators were shown (view 0)
    reason: str = ""


# ------------------------------------------------------------------------------------------------ executor
class BeginRequest(Message):
    grant: ValidatedSegment
    scene: SceneSpec
    backend: str | None = None


class BeginReply(Message):
    backend: str
    tcp: Pose
    # The ``seq`` of the WorldState published of the world the episode began in (the sim backend; None: no
    # simulated world, a robot or a dry run): the state the first re-registration looks at.
    world_seq: int | None = None


class ExecuteRequest(Message):
    validated: ValidatedSegment
    predicted: TwinState  # the twin's committed post-state: what the divergence monitor compares against


class Divergence(Message):
    tcp_m: float
    tcp_rad: float = 0.0  # angle between the executed and the predicted TCP orientation
    objects_m: float = 0.0
    worst_object: str | None = None


class SegmentTiming(Message):
    """The time law a segment was executed on: sample k was commanded at ``k * dt`` s after the segment began, at
    ``progress[k]`` along its waypoints (waypoint index + fraction; the pose between two waypoints is the lerp of
    their positions and the SLERP of their orientations at that fraction, services/executor/motion.py). What an
    export needs to put frames at a fixed rate along what the robot did (``ag export --lerobot``)."""

    dt: float = Field(gt=0)
    progress: list[float] = Field(min_length=1)
    # the arm's joints where the segment began, where the backend knows them
    joints: list[float] | None = None


class ExecuteReply(Message):
    ok: bool
    reason: str = ""
    backend: str
    tcp: Pose
    divergence: Divergence
    task_success: bool | None = None  # judged in the world (sim backend); None where it cannot be judged
    task_detail: str = ""  # why the world's success predicate holds or not
    elapsed_ms: float
    # The ``seq`` of the WorldState published at the segment's end (None: no simulated world): the world state the
    # executor just reached, which the re-registration after it looks at (``ResyncRequest.world_seq``).
    world_seq: int | None = None
    # ``ok`` false, the episode not halted: a validated grasp closed on nothing ([executor] missed_grasp = "retry");
    # the robot is where the twin predicted, the twin must let go of the body it believes held.
    missed_grasp: bool = False
    # The time law the segment ran on (None: refused or ended before it was timed); with ``joints``, where the arm
    # ended (the backend's own measurement where it has one).
    timing: SegmentTiming | None = None
    joints: list[float] | None = None
    touched: list[str] = Field(default_factory=list)  # bodies held or touched (measured: sim world)


class AbortRequest(Message):
    episode_id: str
    reason: str


class AbortReply(Message):
    stopped: bool
    detail: str = ""
    faulted: str | None = None  # the stop could not be delivered: the executor is faulted (and why)


class ExecutorResetRequest(Message):
    """A person checked the robot after a fault and clears it: the executor takes episodes again."""

    operator: str = Field(min_length=1, max_length=200)
    note: str = Field("", max_length=2000)


class ExecutorResetReply(Message):
    cleared: str | None  # the fault that was cleared (None: there was none)


class SyncRequest(Message):
    """The twin re-registered bodies between steps (a ``resync`` grant): the executor's version moves on with it."""

    grant: ValidatedSegment
    state: TwinState  # the re-registered state the grant commits (its digest is the grant's)


class SyncReply(Message):
    version: int


class WorldState(Message):
    """The simulated world's truth (executor, ``sim`` backend only): what the ``sim`` perception source looks at.

    Published after a begin and after every segment, at rest (``moving`` false), and as a segment starts
    (``moving`` true: a camera sees nothing it could re-register from until the world is at rest again).
    """

    episode_id: str
    seq: int = Field(ge=0)
    stamp: float  # unix time the world was in this state, s
    moving: bool = False
    scene: SceneSpec  # the world's own (perturbed) scene: geometry for what a camera can see
    joints: list[float]
    tcp: Pose
    attached: str | None = None
    bodies: list[BodyState]
    particles: list[Vec3] = Field(default_factory=list)  # the liquid's particle centres (water pouring)


# ---------------------------------------------------------------------------------------------- perception
class ObservedPose(Message):
    """A body's pose as a perception source saw it, in the world frame."""

    body: str
    pose: Pose
    confidence: float = Field(ge=0, le=1)

    @model_validator(mode="after")
    def _finite(self) -> ObservedPose:
        # A NaN would pass every threshold comparison as False and be written into the twin's world.
        values = np.array([*self.pose.position, *self.pose.orientation], dtype=np.float64)
        if not np.isfinite(values).all():
            raise ValueError("pose: position and orientation must be finite numbers")
        if not np.linalg.norm(values[3:]) > 1e-6:
            raise ValueError("pose.orientation: a zero quaternion is no rotation")
        return self


class LiquidReading(Message):
    """The share of the scene's liquid one container holds, as a perception source measured it (a scale under it)."""

    container: str
    share: float = Field(ge=0, le=1)
    confidence: float = Field(ge=0, le=1)


class PerceptionFrame(Message):
    """One capture of a perception source: the bodies it saw (a body not listed was not seen), at capture time."""

    source: str
    seq: int = Field(ge=0)
    stamp: (
        float  # unix time of the capture, s (not of the publication: a source's latency is stamp -> arrival)
    )
    episode_id: str = ""  # the episode whose scene the source looks at, where it knows ("" otherwise)
    poses: list[ObservedPose] = Field(default_factory=list)
    liquid: list[LiquidReading] = Field(
        default_factory=list
    )  # the containers it weighs (none: it weighs none)


class ResyncRequest(Message):
    """Between steps: re-register bodies from the observations captured after ``after`` (the world at rest)."""

    episode_id: str
    version: int
    after: float  # unix time: only frames captured later count
    # The simulated world's state the executor reached (its last reply's ``world_seq``): a sim source's frames are
    # of exactly that state, asked for rather than waited for (None: none known; a real camera waits regardless).
    world_seq: int | None = None
    # The gripper reports holding nothing where the twin believes it holds a body (a missed grasp): the twin lets
    # go of it first. Honoured with re-registration off too (then nothing else is corrected).
    gripper_empty: bool = False
    # Touched by the robot since the last one (measured: sim world); one past the safety bound is taken, not a halt.
    touched: list[str] = Field(default_factory=list)
    exact: bool = False  # every consistent observation moves its body, however small (the completion check)


class Correction(Message):
    """One body the twin moved to where a perception source saw it."""

    body: str
    source: str
    position_m: float  # how far the body moved
    rotation_deg: float  # how far it turned
    held: bool = False  # corrected relative to the gripper (a held body slipped)
    observations: int = 0  # observations in the window that agreed
    tipped: bool = False  # past the safety bound, taken where seen because the robot touched it


class LiquidCorrection(Message):
    """A container whose liquid the twin set to what a perception source measured, by moving particles."""

    container: str
    source: str
    believed: float  # the share of the liquid the twin's container held
    observed: float  # the share measured (the median of the window)
    moved: int  # particles moved in (positive) or out (negative)


class ResyncReply(Message):
    state: (
        TwinState  # the twin's state afterwards (unchanged when nothing was corrected or the episode halts)
    )
    corrections: list[Correction] = Field(default_factory=list)
    liquid: list[LiquidCorrection] = Field(
        default_factory=list
    )  # containers whose liquid was set as measured
    grant: ValidatedSegment | None = None  # ``resync`` grant for the executor; None when nothing moved
    # a correction past the safety bound: the episode stops (re-registration never hides a fault)
    halt: str = ""
    frames: int = 0  # frames that were considered
    waited_ms: float = 0.0  # of which waiting for the frames
    elapsed_ms: float = 0.0  # the twin's whole time on the request
    detail: str = ""  # why nothing was corrected, in words


class CaptureRequest(Message):
    """The twin asks every perception source for ``frames`` frames of the world at rest (``ResyncRequest``'s
    ``after`` and ``world_seq``), instead of waiting for the next periodic captures; a source answers within
    ``wait_s`` with what it has."""

    episode_id: str
    after: float  # unix time the world came to rest: no frame captured before it is sent
    world_seq: int | None = None
    frames: int = Field(ge=1, le=64)
    wait_s: float = Field(ge=0, le=30)


class CaptureReply(Message):
    source: str
    frames: list[PerceptionFrame] = Field(default_factory=list)  # oldest first, all of ``episode_id``
    idle: bool = False  # the source sees no world of this episode (a sim source on a robot or a dry run)
    waited_ms: float = 0.0  # how long the source waited for its frames (a camera: its next captures)
    detail: str = ""


# ------------------------------------------------------------------------------------------------- control
class EpisodeEvent(Message):
    episode_id: str
    seq: int
    kind: str
    step: int | None = None
    time: float
    data: dict[str, Any] = Field(default_factory=dict)
