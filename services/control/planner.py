"""Score-guided proposal sampling and the coarse-to-fine schedules of paper Appendix A.

Every feasible candidate's final score S_j shapes a directional prior; the next proposal set draws directions
uniformly from a spherical cap of half-angle θ around the prior's axis (with ``[planner] exploration``, a share drawn
uniformly from the whole sphere keeps exploring) and lengths up to R (``[planner] lengths``). A stage transition
resets guidance and the schedules (t' = 0). Without guidance, and always for ablation AG-VGTG, directions are uniform
on the sphere with the original R0 and N0.

Where the stage constrains the motion (``MotionConstraint``, ``[planner] constrained_proposals``, the project's
addition), each sampled target is projected onto what the constraint allows: a held drawer moves only along its
rail, a carried body with a lift limit only inside its height band; what hangs below the TCP stays above the table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared import tasks
from shared.messages import Proposal, SceneSpec, TwinState
from shared.settings.control import PlannerConfig
from shared.sim import cell, ur5e
from shared.sim.shapes import half_height

TABLE_CLEARANCE = 0.003  # metres between the table and the lowest thing hanging below a proposed TCP
LIFT_MARGIN = 0.004  # metres inside a carried body's height band (its lift limit, the table)


@dataclass(frozen=True)
class Schedule:
    count: int
    radius: float
    theta: float  # radians


def schedule(config: PlannerConfig, stage_step: int) -> Schedule:
    """N, R and θ at semantic-stage step t' (Appendix A, Eq. 5-6; N follows R's decay, rounded half up)."""
    decay_r = math.exp(-config.lambda_r * stage_step)
    decay_theta = math.exp(-config.lambda_theta * stage_step)
    radius = config.r_min + (config.r0 - config.r_min) * decay_r
    theta = config.theta_min + (config.theta0 - config.theta_min) * decay_theta
    count = config.n_min + math.floor((config.n0 - config.n_min) * decay_r + 0.5)
    return Schedule(count=count, radius=radius, theta=theta)


def step_budget(config: PlannerConfig, task_budget: int) -> int:
    """The planned steps after which an episode gives up: the task's own budget (its file's ``max_steps``), under
    ``[planner] max_steps`` when that is set (a ceiling, e.g. for a quick run)."""
    return task_budget if config.max_steps is None else min(task_budget, config.max_steps)


@dataclass(frozen=True)
class DirectionalPrior:
    """Where the next proposals point: a unit axis estimated from every scored direction of the last step.

    ``best_gradient`` (the project's default): the best candidate's direction turned toward the score gradient over
    directions, g = Σ_j (S_j - mean S) d_j: every feasible candidate's score counts, better-than-average directions
    pull and worse ones push. With the best direction alone, a step whose candidates all pointed the wrong way could
    never turn back; the gradient term turns the axis toward where the scores rise. ``score_weighted`` (the paper's
    text, §III-C: "their final scores S_j weight their directions"): the axis is Σ_j S_j d_j. ``softmax``: the axis
    is Σ_j exp((S_j - max S) / τ) d_j: candidates whose scores differ by less than the answers' resolution τ weigh
    alike (a tie at the top averages its directions instead of taking the first), one clearly ahead leads, and
    flat scores leave the axis at the candidates' mean direction, about where the last cone pointed.
    """

    axis: np.ndarray  # (3,) unit

    @classmethod
    def from_scores(
        cls,
        origin: np.ndarray,
        endpoints: list[np.ndarray],
        scores: list[float],
        rule: str = "best_gradient",
        blocked: list[np.ndarray] | None = None,
        temperature: float = 0.5,
    ) -> DirectionalPrior | None:
        """``blocked``: targets of proposals the twin's filter dropped (``[planner] infeasible_penalty``); with
        ``best_gradient`` each counts in the gradient as the step's worst (one point below the lowest score), so the
        axis turns away from where the twin found the way blocked. The best direction is always a feasible one; the
        paper's ``score_weighted`` sum has only positive weights and takes no blocked directions (any weight would
        pull toward them), nor does ``softmax`` (a worst score's weight is negligible there)."""
        directions, kept = [], []
        for end, score in zip(endpoints, scores, strict=True):
            delta = np.asarray(end, dtype=np.float64) - origin
            norm = float(np.linalg.norm(delta))
            if norm > 1e-6:
                directions.append(delta / norm)
                kept.append(score)
        if not directions:
            return None
        feasible = len(directions)
        if rule == "softmax":
            s = np.asarray(kept, dtype=np.float64)
            weights = np.exp((s - s.max()) / temperature)
            axis = (weights[:, None] * np.array(directions)).sum(axis=0)
            if float(np.linalg.norm(axis)) < 1e-9:
                return None
            return cls(axis / np.linalg.norm(axis))
        if blocked and rule != "score_weighted":
            floor = min(kept) - 1.0
            for target in blocked:
                delta = np.asarray(target, dtype=np.float64) - origin
                norm = float(np.linalg.norm(delta))
                if norm > 1e-6:
                    directions.append(delta / norm)
                    kept.append(floor)
        d = np.array(directions)
        s = np.asarray(kept, dtype=np.float64)
        if rule == "score_weighted":
            axis = (s[:, None] * d).sum(axis=0)
            if float(np.linalg.norm(axis)) < 1e-9:
                return None
            return cls(axis / np.linalg.norm(axis))
        best = d[int(np.argmax(s[:feasible]))]
        axis = best.copy()
        gradient = ((s - s.mean())[:, None] * d).sum(axis=0)
        if float(np.linalg.norm(gradient)) > 1e-9:
            axis += gradient / np.linalg.norm(gradient)
        if float(np.linalg.norm(axis)) < 1e-9:  # the gradient exactly opposes the best direction
            axis = best
        return cls(axis / np.linalg.norm(axis))


@dataclass(frozen=True)
class MotionConstraint:
    """Where the stage lets the TCP go from here; proposals are projected onto it.

    ``axis``: a held prismatic link moves the TCP only along this unit axis, by ``travel`` (the joint's remaining
    range, metres, negative = back). ``heights``: the TCP heights allowed (a carried body kept inside its lift band,
    what hangs below the TCP kept above the table).
    """

    axis: np.ndarray | None = None
    travel: tuple[float, float] = (-math.inf, math.inf)
    heights: tuple[float, float] = (-math.inf, math.inf)

    def project(self, origin: np.ndarray, target: np.ndarray) -> np.ndarray:
        target = np.array(target, dtype=np.float64)
        if self.axis is not None:
            along = float(np.clip((target - origin) @ self.axis, *self.travel))
            target = origin + along * self.axis
        else:
            target[2] = float(np.clip(target[2], *self.heights))
        return target


def motion_constraint(
    task: tasks.TaskSpec, stage_index: int, scene: SceneSpec, state: TwinState
) -> MotionConstraint:
    """The constraint of ``stage_index`` in ``state``: from the scene model and the task's stage, not privileged.

    Holding an articulated link (a drawer by its knob), the TCP can only follow the joint, within its limits.
    Otherwise the lowest thing below the TCP (the fingertips, or the held body's bottom) stays above the table, and a
    held body with a lift limit (``max_lift``) stays inside it.
    """
    stage = task.stages[stage_index]
    tcp_z = float(state.tcp.position[2])
    held = state.attached
    if held is not None:
        spec = tasks.body_spec(scene, held)
        if spec.joint is not None:
            axis = tasks.joint_axis(scene, tasks.state_poses(state), held)
            joint = tasks.joint_position(state, held)
            return MotionConstraint(axis=axis, travel=(spec.joint.lower - joint, spec.joint.upper - joint))
        position, _ = tasks.body_pose(scene, state, held)
        lifted = float(position[2]) - (cell.TABLE_HEIGHT + half_height(spec))  # above resting on the table
        low = tcp_z - lifted + TABLE_CLEARANCE
        high = math.inf
        if stage.max_lift is not None and stage.object == held:
            low = tcp_z - lifted + LIFT_MARGIN
            high = tcp_z - lifted + stage.max_lift - LIFT_MARGIN
        return MotionConstraint(heights=(low, max(low, high)))
    return MotionConstraint(
        heights=(cell.TABLE_HEIGHT + ur5e.FINGERTIP_BELOW_TCP + TABLE_CLEARANCE, math.inf)
    )


def sample_cap(axis: np.ndarray, half_angle: float, rng: np.random.Generator) -> np.ndarray:
    """A direction uniform on the spherical cap of ``half_angle`` around ``axis``."""
    axis = axis / np.linalg.norm(axis)
    cos_alpha = 1.0 - rng.uniform() * (1.0 - math.cos(half_angle))
    sin_alpha = math.sqrt(max(0.0, 1.0 - cos_alpha**2))
    phi = rng.uniform(0.0, 2 * math.pi)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    return cos_alpha * axis + sin_alpha * (math.cos(phi) * u + math.sin(phi) * v)


def sample_sphere(rng: np.random.Generator) -> np.ndarray:
    direction = rng.normal(size=3)
    return direction / np.linalg.norm(direction)


class ProposalSampler:
    def __init__(self, config: PlannerConfig) -> None:
        self.config = config
        self.box_min = np.array(config.sample_box_min)
        self.box_max = np.array(config.sample_box_max)

    def propose(
        self,
        origin: np.ndarray,
        plan: Schedule,
        prior: DirectionalPrior | None,
        rng: np.random.Generator,
        constraint: MotionConstraint | None = None,
    ) -> list[Proposal]:
        proposals = []
        for candidate_id in range(1, plan.count + 1):
            target = self._one(origin, plan, prior, rng, constraint)
            proposals.append(Proposal(id=candidate_id, target=tuple(float(x) for x in target)))
        return proposals

    def gaussian(
        self,
        mean: np.ndarray,
        spread: np.ndarray,
        count: int,
        rng: np.random.Generator,
        origin: np.ndarray | None = None,
        constraint: MotionConstraint | None = None,
    ) -> list[Proposal]:
        """Targets drawn from a diagonal Gaussian (the PIVOT-style baseline's refit), inside the sampling box (and
        projected onto ``constraint`` from ``origin``, as every proposal is)."""
        proposals = []
        for candidate_id in range(1, count + 1):
            target = rng.normal(mean, spread)
            if constraint is not None and origin is not None:
                target = constraint.project(origin, target)
            target = np.clip(target, self.box_min, self.box_max)
            proposals.append(Proposal(id=candidate_id, target=tuple(float(x) for x in target)))
        return proposals

    def _length(self, radius: float, rng: np.random.Generator) -> float:
        low, high = self.config.min_length, max(radius, self.config.min_length)
        if self.config.lengths == "uniform":
            return float(rng.uniform(low, high))
        # Log-uniform: the distance still to go is unknown, so every scale is equally likely; uniform lengths would
        # almost never propose the centimetre moves that finish a grasp or a placement.
        return float(low * (high / low) ** rng.uniform())

    def _one(
        self,
        origin: np.ndarray,
        plan: Schedule,
        prior: DirectionalPrior | None,
        rng: np.random.Generator,
        constraint: MotionConstraint | None,
    ) -> np.ndarray:
        target = origin
        for _ in range(32):  # resample targets outside the sampling box, or too short once projected
            # A uniform share keeps exploring: without it a prior built from a step whose candidates all pointed
            # the wrong way can never turn back (every cap lies around a wrong direction).
            if prior is None or rng.uniform() < self.config.exploration:
                direction = sample_sphere(rng)
            else:
                direction = sample_cap(prior.axis, plan.theta, rng)
            target = origin + self._length(plan.radius, rng) * direction
            if constraint is not None:
                target = constraint.project(origin, target)
                if float(np.linalg.norm(target - origin)) < self.config.min_length:
                    continue
            if np.all(target >= self.box_min) and np.all(target <= self.box_max):
                return target
        return np.clip(target, self.box_min, self.box_max)
