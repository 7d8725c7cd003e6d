"""Score-guided proposal sampling and the coarse-to-fine schedules of paper Appendix A.

Every feasible candidate's final score S_j shapes a directional prior; the next proposal set draws directions
uniformly from a spherical cap of half-angle θ around the prior's axis (a share drawn uniformly from the whole
sphere keeps exploring) and log-uniform lengths up to R. A stage transition resets guidance and the schedules (t' = 0). Without guidance,
and always for ablation AG-VGTG, directions are uniform on the sphere with the original R0 and N0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.control.config import PlannerConfig
from shared.messages import Proposal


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


@dataclass(frozen=True)
class DirectionalPrior:
    """Where the next proposals point: a unit axis estimated from every scored direction of the last step.

    The axis is the best candidate's direction turned toward the score gradient over directions,
    g = Σ_j (S_j - mean S) d_j: every feasible candidate's score counts, better-than-average directions pull and
    worse ones push. With the best direction alone, a step whose candidates all pointed the wrong way could never
    turn back; the gradient term turns the axis toward where the scores rise.
    """

    axis: np.ndarray  # (3,) unit

    @classmethod
    def from_scores(
        cls, origin: np.ndarray, endpoints: list[np.ndarray], scores: list[float]
    ) -> DirectionalPrior | None:
        directions, kept = [], []
        for end, score in zip(endpoints, scores, strict=True):
            delta = np.asarray(end, dtype=np.float64) - origin
            norm = float(np.linalg.norm(delta))
            if norm > 1e-6:
                directions.append(delta / norm)
                kept.append(score)
        if not directions:
            return None
        d = np.array(directions)
        s = np.asarray(kept, dtype=np.float64)
        axis = d[int(np.argmax(s))].copy()
        gradient = ((s - s.mean())[:, None] * d).sum(axis=0)
        if float(np.linalg.norm(gradient)) > 1e-9:
            axis += gradient / np.linalg.norm(gradient)
        if float(np.linalg.norm(axis)) < 1e-9:  # the gradient exactly opposes the best direction
            axis = d[int(np.argmax(s))]
        return cls(axis / np.linalg.norm(axis))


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
    ) -> list[Proposal]:
        proposals = []
        for candidate_id in range(1, plan.count + 1):
            target = self._one(origin, plan, prior, rng)
            proposals.append(Proposal(id=candidate_id, target=tuple(float(x) for x in target)))
        return proposals

    def gaussian(
        self, mean: np.ndarray, spread: np.ndarray, count: int, rng: np.random.Generator
    ) -> list[Proposal]:
        """Targets drawn from a diagonal Gaussian (the PIVOT-style baseline's refit), inside the sampling box."""
        proposals = []
        for candidate_id in range(1, count + 1):
            target = np.clip(rng.normal(mean, spread), self.box_min, self.box_max)
            proposals.append(Proposal(id=candidate_id, target=tuple(float(x) for x in target)))
        return proposals

    def _one(
        self, origin: np.ndarray, plan: Schedule, prior: DirectionalPrior | None, rng: np.random.Generator
    ) -> np.ndarray:
        target = origin
        for _ in range(32):  # resample targets outside the sampling box
            # A uniform share keeps exploring: without it a prior built from a step whose candidates all pointed
            # the wrong way can never turn back (every cap lies around a wrong direction).
            if prior is None or rng.uniform() < self.config.exploration:
                direction = sample_sphere(rng)
            else:
                direction = sample_cap(prior.axis, plan.theta, rng)
            # Log-uniform lengths up to R: the distance still to go is unknown, so every scale is equally likely;
            # uniform lengths would almost never propose the centimetre moves that finish a grasp or a placement.
            low, high = self.config.min_length, max(plan.radius, self.config.min_length)
            length = low * (high / low) ** rng.uniform()
            target = origin + length * direction
            if np.all(target >= self.box_min) and np.all(target <= self.box_max):
                return target
        return np.clip(target, self.box_min, self.box_max)
