"""Score-guided proposals and the Appendix A schedules, and proposals that respect a stage's motion constraint
(a held drawer knob on its rail, a carried turtle inside its lift band) checked against the real twin."""

from __future__ import annotations

import itertools
import math
import tomllib

import numpy as np
import pytest

from services.control.planner import (
    LIFT_MARGIN,
    DirectionalPrior,
    ProposalSampler,
    motion_constraint,
    sample_cap,
    schedule,
    step_budget,
)
from services.twin.twin import DigitalTwin
from shared import tasks
from shared.config import PROJECT_ROOT
from shared.errors import ConfigError
from shared.messages import FilterRequest
from shared.settings.control import PlannerConfig
from shared.settings.project import load_project_config
from shared.sim import cell
from tests.conftest import twin_after

CONFIG = PlannerConfig()
PAPER = PlannerConfig(n_min=3)  # Appendix A: N anneals from 8 to 3


@pytest.mark.parametrize(
    ("t", "count", "radius", "theta_deg"),
    [
        pytest.param(0, 8, 0.25, 90.0, id="t0"),
        pytest.param(1, 6, 0.10 + 0.15 * math.exp(-0.693), 30 + 60 * math.exp(-0.712), id="t1"),
        pytest.param(5, 3, 0.10 + 0.15 * math.exp(-0.693 * 5), 30 + 60 * math.exp(-0.712 * 5), id="t5"),
    ],
)
def test_schedules_follow_appendix_a(t, count, radius, theta_deg):
    plan = schedule(PAPER, t)
    assert plan.count == count
    assert plan.radius == pytest.approx(radius)
    assert math.degrees(plan.theta) == pytest.approx(theta_deg)


def test_schedules_anneal_monotonically_to_their_floors():
    plans = [schedule(PAPER, t) for t in range(30)]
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


def test_directions_the_filter_dropped_push_the_prior_away_and_never_become_its_best():
    """A corridor turning left: the best feasible candidate went straight on (+x), the proposals the filter dropped
    lay ahead and to the right (a wall). Counted as the step's worst (``infeasible_penalty``) they turn the axis left
    of straight on; without them the axis stays at +x. The paper's score-weighted sum takes none of them."""
    origin = np.zeros(3)
    ends = [np.array([1.0, 0.0, 0]), np.array([0.0, 1.0, 0])]
    blocked = [np.array([1.0, -0.5, 0]), np.array([1.0, -1.0, 0]), np.array([0.7, -0.2, 0])]
    plain = DirectionalPrior.from_scores(origin, ends, [6.0, 5.0])
    pushed = DirectionalPrior.from_scores(origin, ends, [6.0, 5.0], blocked=blocked)
    assert pushed.axis[1] > plain.axis[1] + 0.1 and pushed.axis[0] > 0  # turned left, still forward
    weighted = DirectionalPrior.from_scores(origin, ends, [6.0, 5.0], rule="score_weighted", blocked=blocked)
    assert weighted.axis == pytest.approx(
        DirectionalPrior.from_scores(origin, ends, [6.0, 5.0], rule="score_weighted").axis
    )
    # However many were dropped, the best direction is a feasible candidate's: one feasible, pointing +y.
    lone = DirectionalPrior.from_scores(origin, [np.array([0.0, 1.0, 0])], [2.0], blocked=blocked)
    assert lone.axis[1] > 0.7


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


def test_the_score_weighted_prior_is_the_papers_weighted_mean_of_directions():
    origin = np.zeros(3)
    ends = [np.array([1.0, 0, 0]), np.array([0, 1.0, 0])]
    prior = DirectionalPrior.from_scores(origin, ends, [3.0, 1.0], rule="score_weighted")
    assert prior.axis == pytest.approx(np.array([3.0, 1.0, 0.0]) / math.hypot(3.0, 1.0))


def test_the_softmax_prior_averages_ties_and_follows_a_clear_winner():
    origin = np.zeros(3)
    ends = [np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, -1.0, 0])]
    # Two tied at the top: their mean direction, not the first of them (best_gradient takes +x as "best").
    tied = DirectionalPrior.from_scores(origin, ends, [7.0, 7.0, 2.0], rule="softmax", temperature=0.5)
    assert tied.axis == pytest.approx(np.array([1.0, 1.0, 0.0]) / math.sqrt(2), abs=1e-3)
    # One clearly ahead (2 points, four temperatures): it leads.
    ahead = DirectionalPrior.from_scores(origin, ends, [9.0, 7.0, 7.0], rule="softmax", temperature=0.5)
    assert float(ahead.axis @ np.array([1.0, 0, 0])) > 0.999
    # Flat scores: the candidates' mean direction, where the last cone pointed.
    flat = DirectionalPrior.from_scores(origin, ends, [5.0, 5.0, 5.0], rule="softmax")
    assert flat.axis == pytest.approx(np.array([1.0, 0.0, 0.0]))


def test_uniform_lengths_fill_the_radius_evenly():
    sampler = ProposalSampler(CONFIG.model_copy(update={"lengths": "uniform"}))
    origin = np.array([0.0, 0.0, 0.95])
    plan = schedule(CONFIG, 0)
    rng = np.random.default_rng(0)
    lengths = [
        np.linalg.norm(np.array(p.target) - origin)
        for _ in range(100)
        for p in sampler.propose(origin, plan, None, rng)
    ]
    # Uniform in [min_length, R]: the median sits half way; log-uniform would put it at sqrt(min_length * R).
    assert np.median(lengths) == pytest.approx((CONFIG.min_length + plan.radius) / 2, rel=0.1)


# ----------------------------------------------------------------------------------- constrained proposals
def _filtered(twin: DigitalTwin, stage: int, proposals) -> list[str]:
    reply = twin.filter(
        FilterRequest(episode_id="ep", version=twin.version, stage=stage, proposals=proposals)
    )
    return [o.reason.split("@")[0] for o in reply.outcomes]


def test_a_held_drawer_knob_gets_proposals_along_its_rail():
    twin = twin_after("drawer_retrieval", 0, 1)  # the knob is held; stage 1 pulls the drawer open
    try:
        state = twin.snapshot()
        assert state.attached == "drawer"
        constraint = motion_constraint(twin.task, 1, twin.scene, state)
        axis = tasks.joint_axis(twin.scene, tasks.state_poses(state), "drawer")
        assert constraint.axis == pytest.approx(axis)
        origin = np.array(state.tcp.position)
        joint = tasks.joint_position(state, "drawer")
        spec = tasks.body_spec(twin.scene, "drawer").joint
        sampler = ProposalSampler(CONFIG)
        rng = np.random.default_rng(0)
        plan = schedule(CONFIG, 0)
        proposals = sampler.propose(origin, plan, None, rng, constraint)
        for p in proposals:
            delta = np.array(p.target) - origin
            along = float(delta @ axis)
            assert np.linalg.norm(delta - along * axis) < 1e-9  # on the rail
            assert spec.lower - 1e-9 <= joint + along <= spec.upper + 1e-9  # within the joint's range
            assert abs(along) >= CONFIG.min_length - 1e-9
        # The twin keeps every one of them; free directions mostly tear the knob off its rail.
        assert not any(r.startswith("dropped") or "detached" in r for r in _filtered(twin, 1, proposals))
        free = sampler.propose(origin, plan, None, np.random.default_rng(0))
        assert sum("detached" in r for r in _filtered(twin, 1, free)) >= len(free) // 2
    finally:
        twin.close()


def test_a_carried_body_with_a_lift_limit_gets_proposals_inside_its_band():
    twin = twin_after("maze_navigation", 0, 1)  # the turtle is held; stage 1 keeps it below the wall tops
    try:
        state = twin.snapshot()
        stage = twin.task.stages[1]
        constraint = motion_constraint(twin.task, 1, twin.scene, state)
        turtle = tasks.body_spec(twin.scene, "turtle")
        rest = cell.TABLE_HEIGHT + turtle.size[2] / 2
        lifted = state.body("turtle").position[2] - rest
        tcp_z = state.tcp.position[2]
        low, high = constraint.heights
        assert low == pytest.approx(tcp_z - lifted + LIFT_MARGIN)
        assert high == pytest.approx(tcp_z - lifted + stage.max_lift - LIFT_MARGIN)
        origin = np.array(state.tcp.position)
        proposals = ProposalSampler(CONFIG).propose(
            origin, schedule(CONFIG, 0), None, np.random.default_rng(1), constraint
        )
        assert all(low - 1e-9 <= p.target[2] <= high + 1e-9 for p in proposals)
        assert not any("lifted" in r or "table" in r for r in _filtered(twin, 1, proposals))
    finally:
        twin.close()


def _departures() -> dict[str, tuple[str, str]]:
    """The README's "Departures from the paper's method" table: option -> (default, paper's setting) as written."""
    text = (PROJECT_ROOT / "services" / "control" / "README.md").read_text()
    section = text[text.index("### Departures from the paper's method") :]
    section = section[: section.index("\n\n", section.index("| option |"))]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 3 and cells[0].startswith("`"):
            rows[cells[0].strip("`")] = (cells[1], cells[2])
    return rows


def _literal(text: str) -> object:
    """The value a table cell starts with (``0 (never hold)`` -> 0, ```uniform``` -> "uniform")."""
    word = text.split(" (")[0].strip().strip("`")
    return tomllib.loads(f"v = {word if word[:1].isdigit() or word in ('true', 'false') else repr(word)}")[
        "v"
    ]


def test_every_departure_is_an_option_whose_paper_setting_is_the_paper_preset():
    rows = _departures()
    assert {"exploration", "lengths", "prior", "barren_reset", "n_min", "constrained_proposals",
            "hold_alignment", "hold_shrink", "hold_widen", "transition_gate", "rejection_penalty",
            "infeasible_penalty"} <= set(rows)  # fmt: skip
    default, _ = load_project_config(PROJECT_ROOT / "configs" / "default.toml")
    paper, _ = load_project_config(PROJECT_ROOT / "configs" / "paper.toml")
    for option, (project, literal) in rows.items():
        assert option in PlannerConfig.model_fields, option
        assert getattr(default.planner, option) == _literal(project), option
        if literal.startswith("—"):  # no paper counterpart (how long a held step may repeat)
            continue
        assert getattr(paper.planner, option) == _literal(literal), option
        assert getattr(paper.planner, option) != getattr(default.planner, option), option
    # The preset changes nothing but the departures: every other key is the default's, except the paper's serial,
    # never re-registering loop that ends on the completion signal, and its views without a detail inset (outside
    # [planner]: the control README's second table).
    control = ("plan_ahead", "confirm_completion", "stage_regression")
    assert not paper.twin.resync and not any(getattr(paper.control, k) for k in control)
    assert default.resync_enabled and all(getattr(default.control, k) for k in control)
    others = paper.model_dump(exclude={"planner"})
    others["twin"]["resync"] = default.twin.resync
    assert default.render.inset.enabled and not paper.render.inset.enabled  # the paper draws no inset
    others["render"]["inset"]["enabled"] = default.render.inset.enabled
    for key in control:
        others["control"][key] = getattr(default.control, key)
    assert others == default.model_dump(exclude={"planner"})
    changed = {k for k, v in paper.planner.model_dump().items() if v != getattr(default.planner, k)}
    assert changed == {k for k, (_, literal) in rows.items() if not literal.startswith("—")}


def test_a_preset_extends_its_base_table_by_table_and_a_cycle_is_an_error(tmp_path):
    base = tmp_path / "base.toml"
    base.write_text(
        'cell = "b"\n[planner]\nn0 = 6\nn_min = 5\n[[evaluators]]\nname = "oracle"\nprovider = "oracle"\n'
    )
    preset = tmp_path / "preset.toml"
    preset.write_text('extends = "base.toml"\n[planner]\nn_min = 3\n')
    config, _ = load_project_config(preset, ["planner.exploration=0.0"])
    assert (config.cell, config.planner.n0, config.planner.n_min, config.planner.exploration) == (
        "b",
        6,
        3,
        0.0,
    )
    assert [e.name for e in config.evaluators] == ["oracle"]
    base.write_text('extends = "preset.toml"\n')
    with pytest.raises(ConfigError, match="cycle"):
        load_project_config(preset)


def test_the_study_preset_turns_on_the_perception_noise_and_changes_nothing_else():
    default, _ = load_project_config(PROJECT_ROOT / "configs" / "default.toml")
    study, _ = load_project_config(PROJECT_ROOT / "configs" / "study.toml")
    assert study.model_dump(exclude={"evaluators"}) == default.model_dump(exclude={"evaluators"})
    (oracle,) = study.evaluators
    assert oracle.provider == "oracle" and oracle.noise > 0
    assert oracle.model_dump(exclude={"noise"}) == default.evaluators[0].model_dump(exclude={"noise"})


def test_the_sensitivity_presets_are_the_study_at_another_correlation_length():
    study, _ = load_project_config(PROJECT_ROOT / "configs" / "study.toml")
    assert study.evaluators[0].correlation_m == 0.02 and study.evaluators[0].fresh == 0.0
    for name, length in (("study-fresh", 0.0), ("study-10cm", 0.10)):
        preset, _ = load_project_config(PROJECT_ROOT / "configs" / f"{name}.toml")
        assert preset.model_dump(exclude={"evaluators"}) == study.model_dump(exclude={"evaluators"})
        (oracle,) = preset.evaluators
        assert oracle.correlation_m == length
        assert oracle.model_dump(exclude={"correlation_m"}) == study.evaluators[0].model_dump(
            exclude={"correlation_m"}
        )


def test_each_task_plans_within_its_own_step_budget_unless_the_planner_caps_it() -> None:
    """The task files' budgets (80-140 steps) govern; ``[planner] max_steps`` only lowers them (a quick run)."""
    budgets = {name: tasks.load_task(name).max_steps for name in tasks.task_names()}
    assert budgets["tape_stacking"] == 120 and budgets["waste_sorting"] == 140
    default = load_project_config(PROJECT_ROOT / "configs" / "default.toml")[0].planner
    assert default.max_steps is None
    for budget in budgets.values():
        assert step_budget(default, budget) == budget
        assert step_budget(PlannerConfig(max_steps=50), budget) == min(budget, 50)
        assert step_budget(PlannerConfig(max_steps=500), budget) == budget
