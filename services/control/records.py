"""What the episode loop records: the REST API's response models and the store's rows (the paper's execution logs)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field

from shared.messages import EpisodeStatus, JudgedBy, Variant


class CandidateRecord(BaseModel):
    id: int
    target: tuple[float, float, float]
    status: str  # ok | prefix | dropped
    reason: str
    waypoints: int = 0
    endpoint: tuple[float, float, float] | None = None
    score: float | None = None  # S_j


class StepRecord(BaseModel):
    index: int
    # The step's index in the serial loop: ``index`` less the steps before it that were planned ahead and discarded
    # or that nobody answered (outages). What the evaluators' questions are numbered by (their seeded noise is keyed
    # by it), so a planned-ahead episode, or one with an outage, asks the serial loop's questions; None in records
    # from before it (then ``index``).
    serial_index: int | None = None
    stage: int
    stage_name: str
    stage_step: int  # t'
    count: int  # N_t'
    radius: float  # R_t'
    theta_deg: float  # θ_t'
    version: int  # the state the step planned from
    # What replay needs to ask an evaluator again: the state planned from and the feasible segments as filtered.
    state: dict[str, Any] | None = None
    segments: list[dict[str, Any]] = Field(default_factory=list)
    candidates: list[CandidateRecord] = Field(default_factory=list)
    feasible: int = 0
    chosen: int | None = None
    chosen_score: float | None = None
    active_views: list[int] = Field(default_factory=list)
    replacements: list[tuple[int, int]] = Field(default_factory=list)
    views: list[dict[str, Any]] = Field(default_factory=list)  # s_v, q_v, σ_v, α_v per view
    evaluators: list[dict[str, Any]] = Field(default_factory=list)
    assessments: list[dict[str, Any]] = Field(
        default_factory=list
    )  # every evaluator's parsed (and raw) answer
    signals: dict[str, Any] = Field(default_factory=dict)
    # The orientation relation applied in this step's filter (the evaluators' judgement of an earlier step of the
    # stage), and the TCP target the twin converted it into (Eq. 4) or a grasp's alignment.
    relation: dict[str, Any] | None = None
    orientation_target: tuple[float, float, float, float] | None = None
    validation: dict[str, Any] = Field(default_factory=dict)
    execution: dict[str, Any] = Field(default_factory=dict)
    timings_ms: dict[str, float] = Field(default_factory=dict)
    vlm_calls: int = 0
    tokens: int = 0
    speculation: str = "off"  # [fusion] speculate: hit (one evaluator round), miss (asked again), off
    rounds: int = 0  # evaluator rounds on the step's critical path
    speculative_calls: int = 0  # calls spent on speculated sets whose answer was not used (in vlm_calls too)
    speculated_sets: int = 0  # [fusion] speculate_sets: the active-view sets asked speculatively
    pivot: list[dict[str, Any]] = Field(default_factory=list)  # PIVOT-style baseline: each iteration's picks
    # A policy:<name> episode: the query that gave the chunk, the action (as sent and as a TCP target), the gripper.
    policy: dict[str, Any] = Field(default_factory=dict)
    outcome: str = ""  # what this step led to, in words
    # Re-registration before this step planned ([twin] resync): which bodies moved, by how much, from which source,
    # and which containers' liquid was set to what a source weighed.
    resync: dict[str, Any] = Field(default_factory=dict)
    # The completion check after this step signalled completion ([control] confirm_completion): the re-registration,
    # every evaluator's answer, the verdict, the stage gone on in, its cost (services/control/completion.py).
    confirmation: dict[str, Any] = Field(default_factory=dict)
    # Stored images of the step: view id (as text) or "layout" -> content-addressed file name in the store.
    images: dict[str, str] = Field(default_factory=dict)

    @property
    def decided(self) -> bool:
        """Whether the step is one of the loop's decisions: not planned ahead and discarded, not an outage that
        nobody answered (the steps ``serial_index`` counts)."""
        return not self.outcome.startswith(("discarded", "outage"))


def decisions(steps: list[StepRecord]) -> list[dict[str, Any]]:
    """Everything the loop decided at each step that counts (a step planned ahead and discarded, or one nobody
    answered, is not a decision),
    and what it decided from: the state planned from, the schedule, every proposal and its filter outcome, the
    choice and its score, the views, the signals, what validation and the robot did and what re-registration
    corrected. Two runs of one seeded episode (serial or planned ahead, loaded or idle) must give equal lists.

    Left out is what legitimately differs between runs: the state's version (a twin's counter runs across the
    episodes it served), times, costs of discarded steps, and how the steps are numbered in the record."""
    rows = []
    for step in steps:
        if not step.decided:
            continue
        state = {k: v for k, v in (step.state or {}).items() if k not in ("version", "episode_id")}
        resync = step.resync or {}
        rows.append(
            {
                "step": step.index if step.serial_index is None else step.serial_index,
                "stage": step.stage,
                "schedule": (step.stage_step, step.count, step.radius, step.theta_deg),
                "state": state,
                "relation": step.relation,
                "candidates": [(c.id, c.target, c.status, c.reason, c.endpoint) for c in step.candidates],
                "chosen": (step.chosen, step.chosen_score),
                "views": (step.active_views, step.replacements),
                "signals": step.signals,
                "orientation_target": step.orientation_target,
                "validation": step.validation,
                "execution": _without_timing(step.execution),
                "resync": (resync.get("corrections"), resync.get("liquid") or None, resync.get("halt")),
                "outcome": step.outcome,
            }
        )
    return rows


def first_difference(
    first: list[StepRecord],
    second: list[StepRecord],
    names: tuple[str, str] = ("in the first", "in the second"),
) -> str | None:
    """Where two runs' decisions (``decisions``) first differ, in words (the step and the fields that differ); None
    where they are the same. ``names`` say which run is which when only their counts differ."""
    ours, theirs = decisions(first), decisions(second)
    for mine, other in zip(ours, theirs, strict=False):
        if mine != other:
            fields = [k for k in mine if mine[k] != other.get(k)]
            return f"step {mine['step']}: {', '.join(fields)}"
    if len(ours) != len(theirs):
        return f"{len(ours)} decisions {names[0]}, {len(theirs)} {names[1]}"
    return None


def _without_timing(execution: dict[str, Any] | None) -> dict[str, Any] | None:
    """The execution record as a decision: the re-registration a missed grasp's let-go ran is kept for what it
    corrected and whether it halted, not for its times and the twin's version numbers."""
    if execution is None or "let_go" not in execution:
        return execution
    let_go = execution["let_go"] or {}
    return {**execution, "let_go": (let_go.get("corrections"), let_go.get("halt"))}


class EpisodeRequest(BaseModel):
    """Body of ``POST /episodes``."""

    model_config = {"extra": "forbid"}

    task: str = Field(description="a task name, see GET /tasks")
    instruction: str | None = Field(
        None, max_length=2000, description="overrides the task's default instruction"
    )
    seed: int = Field(0, ge=0, le=2**31 - 1)
    variant: Variant = "full"
    evaluators: list[str] | None = Field(
        None, min_length=1, description="configured evaluator names (default: all)"
    )
    backend: str | None = Field(None, description="an enabled executor backend (default: the configured one)")


class VerdictRequest(BaseModel):
    """Body of ``POST /episodes/{id}/verdict``: a person's judgement of a ``completed`` episode's real outcome."""

    model_config = {"extra": "forbid"}

    success: bool = Field(description="whether the task is achieved in the real cell")
    note: str = Field("", max_length=2000, description="what the person saw")


class EpisodeSummary(BaseModel):
    id: str
    status: EpisodeStatus


class StepSummary(BaseModel):
    """One step in a few fields (``GET /episodes/{id}/steps``); the whole step is ``GET .../steps/{n}``."""

    index: int
    stage: int
    stage_name: str
    stage_step: int
    proposed: int  # candidates sampled
    feasible: int  # candidates the twin kept
    chosen: int | None
    chosen_score: float | None
    active_views: list[int]
    signals: dict[str, Any]
    outcome: str
    total_ms: float
    vlm_calls: int

    @staticmethod
    def fields_of(step: StepRecord) -> dict[str, Any]:
        """Everything of ``step`` that its summary shows (also what tells whether a cached summary is stale)."""
        return {
            "index": step.index,
            "stage": step.stage,
            "stage_name": step.stage_name,
            "stage_step": step.stage_step,
            "proposed": len(step.candidates),
            "feasible": step.feasible,
            "chosen": step.chosen,
            "chosen_score": step.chosen_score,
            "active_views": step.active_views,
            "signals": step.signals,
            "outcome": step.outcome,
            "total_ms": step.timings_ms.get("total_ms", 0.0),
            "vlm_calls": step.vlm_calls,
        }

    @classmethod
    def of(cls, step: StepRecord) -> StepSummary:
        return cls(**cls.fields_of(step))


class EpisodeRecord(BaseModel):
    id: str
    task: str
    instruction: str
    seed: int
    variant: Variant
    evaluators: list[str]
    backend: str
    status: EpisodeStatus
    reason: str = ""
    run: str | None = None  # the benchmark run that started it (``ag bench tasks``); None from the REST API
    # The configuration a benchmark ran it under (``ag bench tasks --label``, default the config file's stem:
    # "default", "paper", "study"), so that a report of several runs shows each preset's row beside the others.
    setup: str | None = None
    # Who judged the outcome (README, "What runs", step 6): "world" where the backend observes the task (the simulated
    # world), "twin" where only the twin's simulation does (dry run, the real robot), "operator" after a verdict.
    judged_by: JudgedBy | None = None
    verdict: dict[str, Any] | None = None  # the operator's verdict: success, note, time
    created_at: float
    finished_at: float | None = None
    stage: int = 0
    scene: dict[str, Any] | None = (
        None  # the twin's scene of this episode (replay rebuilds the oracle from it)
    )
    # Totals over the steps: what the episode cost in evaluator use.
    vlm_calls: int = 0
    tokens: int = 0
    cost_usd: float = 0.0
    steps: list[StepRecord] = Field(default_factory=list)


class EpisodeOverview(BaseModel):
    """``GET /episodes/{id}``: the episode without its steps' records, however long it grows.

    ``steps`` counts them; ``last_step`` is the newest one's summary; ``links`` lead to the paged step summaries,
    one whole step, the event stream and the abort and verdict endpoints.
    """

    id: str
    task: str
    instruction: str
    seed: int
    variant: Variant
    evaluators: list[str]
    backend: str
    status: EpisodeStatus
    judged_by: JudgedBy | None = None
    verdict: dict[str, Any] | None = None
    reason: str = ""
    created_at: float
    finished_at: float | None = None
    stage: int = 0
    run: str | None = None
    setup: str | None = None
    vlm_calls: int = 0
    tokens: int = 0
    cost_usd: float = 0.0
    steps: int = 0
    last_step: StepSummary | None = None
    links: dict[str, str] = Field(default_factory=dict)

    @classmethod
    def of(cls, record: EpisodeRecord, steps: int, last: StepRecord | None) -> EpisodeOverview:
        base = f"/episodes/{record.id}"
        links = {
            "self": base,
            "steps": f"{base}/steps",
            "events": f"{base}/events",
            "abort": f"{base}/abort",
            "verdict": f"{base}/verdict",
        }
        if last is not None:
            links["last_step"] = f"{base}/steps/{last.index}"
        fields = record.model_dump(exclude={"steps", "scene"})
        return cls(
            **fields, steps=steps, last_step=None if last is None else StepSummary.of(last), links=links
        )
