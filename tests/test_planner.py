"""Score-guided proposals and the Appendix A schedules."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from services.control.config import PlannerConfig
from services.control.planner import DirectionalPrior, ProposalSampler, sample_cap, schedule

CONFIG = PlannerConfig()


@pytest.mark.parametrize(
    ("t", "count", "radius", "theta_deg"),
    [
        pytest.param(0, 8, 0.25, 90.0, id="t0"),
        pytest.param(1, 6, 0.10 + 0.15 * math.exp(-0.693), 30 + 60 * math.exp(-0.712), id="t1"),
        pytest.param(5, 3, 0.10 + 0.15 * math.exp(-0.693 * 5), 30 + 60 * math.exp(-0.712 * 5), id="t5"),
    ],
)
def test_schedules_follow_appendix_a(t, count, radius, theta_deg):
    plan = schedule(CONFIG, t)
    assert plan.count == count
    assert plan.radius == pytest.approx(radius)
    assert math.degrees(plan.theta) == pytest.approx(theta_deg)


def test_schedules_anneal_monotonically_to_their_floors():
    plans = [schedule(CONFIG, t) for t in range(30)]
    assert all(
        a.radius >= b.radius and a.theta >= b.theta and a.count >= b.count
        for a, b in itertools.pairwise(plans)
    )
    assert plans[-1].count == 3 and plans[-1].radius == pytest.approx(0.10, abs=1e-6)
    assert math.degrees(plans[-1].theta) == pytest.approx(30.0, abs=1e-3)


def test_cap_samples_stay_within_the_half_angle():
    rng = np.random.default_rng(0)
    axis = np.array([0.0, 0.6, 0.8])
    angles = [
        math.degrees(math.acos(np.clip(sample_cap(axis, math.radians(30), rng) @ axis, -1, 1)))
        for _ in range(500)
    ]
    assert max(angles) <= 30.0 + 1e-6 and min(angles) >= 0.0
    assert np.mean(angles) > 15.0  # uniform on the cap, not bunched at the axis


def test_the_prior_points_at_high_scoring_directions():
    origin = np.zeros(3)
    ends = [np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([-1.0, 0, 0]), np.array([0, -1.0, 0])]
    prior = DirectionalPrior.from_scores(origin, ends, [9.0, 6.0, 2.0, 3.0])
    assert prior is not None
    assert prior.axis @ ends[0] > 0.8 and prior.axis @ ends[1] > 0  # the best, turned toward the second best
    sampler = ProposalSampler(
        CONFIG.model_copy(
            update={"exploration": 0.0, "sample_box_min": (-9, -9, -9), "sample_box_max": (9, 9, 9)}
        )
    )
    plan = schedule(CONFIG, 5)
    proposals = sampler.propose(origin, plan, prior, np.random.default_rng(1))
    directions = [np.array(p.target) / np.linalg.norm(p.target) for p in proposals]
    assert all(d @ prior.axis >= math.cos(plan.theta) - 1e-9 for d in directions)


def test_the_prior_turns_away_when_every_candidate_was_bad():
    origin = np.zeros(3)
    # All three went +x; the least bad one leaned toward +y: the axis must turn toward +y.
    ends = [np.array([1.0, 0.3, 0]), np.array([1.0, 0.0, 0]), np.array([1.0, -0.3, 0])]
    prior = DirectionalPrior.from_scores(origin, ends, [3.0, 2.5, 2.0])
    best = ends[0] / np.linalg.norm(ends[0])
    assert prior.axis[1] > best[1] + 0.3


def test_proposals_respect_lengths_and_the_sampling_box():
    sampler = ProposalSampler(CONFIG)
    origin = np.array([0.0, 0.0, 0.75])
    rng = np.random.default_rng(3)
    for t in (0, 3, 10):
        plan = schedule(CONFIG, t)
        for p in sampler.propose(origin, plan, None, rng):
            target = np.array(p.target)
            assert np.all(target >= CONFIG.sample_box_min) and np.all(target <= CONFIG.sample_box_max)
            assert np.linalg.norm(target - origin) <= plan.radius + 1e-9
    assert [p.id for p in sampler.propose(origin, schedule(CONFIG, 0), None, rng)] == list(range(1, 9))
