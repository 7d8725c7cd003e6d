"""The planning loop over the real services (separate processes): every variant runs an episode with its own
behaviour, a dead evaluator out of three leaves the episode running, and the lazy view policy asks fewer questions
than the eager one for the same decision."""

from __future__ import annotations

import math
import signal

import pytest

from services.cli.supervisor import MAX_RESTARTS
from services.control.planner import schedule
from shared.config import PROJECT_ROOT
from shared.settings.control import PlannerConfig
from shared.settings.project import load_project_config

from .conftest import run_episode, running_system

pytestmark = pytest.mark.slow

EVALUATORS = (
    "evaluators=["
    + ", ".join(f'{{name = "o{k}", provider = "oracle", seed = {k}, timeout_s = 5.0}}' for k in (1, 2, 3))
    + "]"
)


@pytest.fixture
async def system(tmp_path):
    async with running_system(tmp_path, EVALUATORS, "planner.max_steps=4") as (supervisor, client, _):
        yield supervisor, client


async def test_every_variant_runs_an_episode_with_its_own_behaviour(system):
    """Every variant (full, svt, mvecw, vgtg, rcrm, pivot) runs an episode with its own behaviour. Slow: every
    service as its own process under ag up's supervisor, an episode through them, one episode per variant with
    three evaluators."""
    _, client = system
    records = {}
    for variant in ("full", "svt", "mvecw", "vgtg", "rcrm", "pivot"):
        record = await run_episode(
            client, {"task": "sponge_stacking", "seed": 2, "variant": variant, "evaluators": ["o1"]}
        )
        assert record["status"] in ("succeeded", "failed"), record
        assert record["steps"], variant
        records[variant] = record
    full = records["full"]["steps"][0]
    assert (
        len(full["active_views"]) == 3 and len([v for v in full["views"] if v["rank_score"] is not None]) == 8
    )
    assert full["orientation_target"] is not None  # the grasp stage aligns the jaw (rigid transfer)
    # svt: one holistic score fills every criterion
    for assessment in records["svt"]["steps"][0]["assessments"]:
        for view in assessment["views"]:
            for s in view["scores"]:
                assert s["safety"] == s["alignment"] == s["efficiency"] == s["plausibility"]
    # mvecw: the canonical view alone, nothing ranked or replaced
    for step in records["mvecw"]["steps"]:
        assert step["active_views"] == [1] and step["replacements"] == []
        assert all(v["rank_score"] is None for v in step["views"])
    # vgtg: no schedule, no guidance: N0 and R0 on every step, directions on the whole sphere
    assert all(s["count"] == 8 and s["radius"] == pytest.approx(0.25) for s in records["vgtg"]["steps"])
    assert all(s["theta_deg"] == 180.0 for s in records["vgtg"]["steps"])
    # The oracle answers in the protocol's terms: every stored criterion score an integer 1-10, clarity 0-10.
    stored = [
        view
        for record in records.values()
        for step in record["steps"]
        for assessment in step["assessments"]
        for view in assessment["views"]
    ]
    assert len(stored) > 20
    for view in stored:
        assert view["clarity"] == int(view["clarity"]) and 0 <= view["clarity"] <= 10
        for score in view["scores"]:
            values = [score[k] for k in ("safety", "alignment", "efficiency", "plausibility")]
            assert all(v == int(v) and 1 <= v <= 10 for v in values), score
    planner = PlannerConfig()  # the project's default (configs/default.toml sets the same n_min)
    assert [s["count"] for s in records["full"]["steps"][:3]] == [
        schedule(planner, t).count for t in range(3)
    ]
    # rcrm: no orientation-sensitive rigid transfer of a held object, but the grasp's alignment stays. The held-object
    # half is the twin's test (tests/test_twin.py, test_rcrm_keeps_the_grasp_alignment_...): this 4-step episode
    # never leaves the grasp stage, so a check of its place steps here would check nothing.
    assert records["rcrm"]["steps"][0]["stage_name"] == "grasp"
    assert records["rcrm"]["steps"][0]["orientation_target"] is not None
    # pivot: pick, refit, resample for the configured iterations on the canonical view
    picked = [s for s in records["pivot"]["steps"] if s["chosen"] is not None]
    assert picked, [s["outcome"] for s in records["pivot"]["steps"]]
    for step in picked:
        assert len(step["pivot"]) == 3 and step["active_views"] == [1]


async def test_a_dead_evaluator_out_of_three_does_not_stop_the_episode(system):
    """One of three evaluators dead: its share is left out and the episode goes on. Slow: every service as its
    own process under ag up's supervisor, an episode through them, three evaluators, one killed."""
    supervisor, client = system
    dead = next(c for c in supervisor.children if c.service == "evaluator" and c.instance == "o3")
    dead.restarts = MAX_RESTARTS  # it stays dead: ag up has restarted it as often as it will
    dead.process.send_signal(signal.SIGKILL)
    await dead.process.wait()
    record = await run_episode(
        client, {"task": "sponge_stacking", "seed": 2, "evaluators": ["o1", "o2", "o3"]}
    )
    assert record["status"] == "failed" and "step limit" in record["reason"], record["reason"]
    assert len(record["steps"]) == 4
    for step in record["steps"]:
        assert step["chosen"] is not None  # o1 and o2 kept deciding
        outcomes = {e["evaluator"]: e for e in step["evaluators"]}
        assert outcomes["o1"]["ok"] and outcomes["o2"]["ok"]
    # o3 was left out with its reason at every step.
    for step in record["steps"]:
        left_out = {e["evaluator"]: e for e in step["evaluators"]}["o3"]
        assert not left_out["ok"] and left_out["reason"]


async def test_lazy_view_ranking_asks_fewer_questions_than_eager(tmp_path):
    """The lazy ranking policy asks fewer questions than eager for the same episode. Slow: every service as
    its own process under ag up's supervisor, an episode through them, one episode per policy."""
    calls = {}
    for policy in ("eager", "lazy"):
        extra = (EVALUATORS, f'fusion.unused_views="{policy}"', "planner.max_steps=2")
        async with running_system(tmp_path / policy, *extra) as (_, client, _):
            record = await run_episode(client, {"task": "sponge_stacking", "seed": 2, "evaluators": ["o1"]})
        calls[policy] = [s["vlm_calls"] for s in record["steps"]]
    assert calls["eager"] == [9, 9]  # 8 ranking prompts + 1 assessment
    assert calls["lazy"] and all(3 + 1 <= lazy < 9 for lazy in calls["lazy"]), calls


async def test_nothing_feasible_gives_up_after_the_barren_budget_without_waiting(tmp_path):
    # Every target is clipped into a box 2.8 m from the robot and no prefix is long enough to keep: nothing is
    # feasible. The twin has answered, so the loop resamples at once; only an unanswered step backs off.
    """With nothing feasible the episode gives up after the barren budget, at once, without backing off. Slow:
    every service as its own process under ag up's supervisor, an episode through them."""
    extra = (
        "planner.sample_box_min=[2.0, 2.0, 0.8]",
        "planner.sample_box_max=[2.1, 2.1, 0.9]",
        "twin.min_prefix_waypoints=1000",
        "planner.max_barren_steps=3",
        "planner.barren_backoff_s=60",
    )
    async with running_system(tmp_path, *extra) as (_, client, _):
        record = await run_episode(client, {"task": "sponge_stacking", "seed": 2})
    assert record["status"] == "failed"
    assert record["reason"] == "3 barren steps in a row: no feasible candidate", record["reason"]
    assert [s["outcome"] for s in record["steps"]] == ["no feasible candidate"] * 3
    assert all(
        s["candidates"] and all(o["status"] == "dropped" for o in s["candidates"]) for s in record["steps"]
    )
    # A backoff would have slept 5 s (the cap) after each of the first two steps.
    assert record["finished_at"] - record["created_at"] < 5.0


async def test_the_paper_preset_runs_the_papers_literal_loop(tmp_path):
    """configs/paper.toml itself: N, R and θ follow Appendix A on every step (N 8 -> 3, no trust region, no widened
    cap), the record states the cone actually sampled (180° without guidance: a stage's first step), every chosen
    candidate proceeds (no held step), and no episode ends for barren steps.

    Slow: every service as its own process under ag up's supervisor, an episode through them (configs/paper.toml)."""
    async with running_system(tmp_path, "planner.max_steps=5", config_file="paper.toml") as (_, client, _):
        record = await run_episode(client, {"task": "sponge_stacking", "seed": 2})
    paper, _ = load_project_config(PROJECT_ROOT / "configs" / "paper.toml")
    assert paper.planner.max_barren_steps == 0 and paper.planner.prior == "score_weighted"
    steps = record["steps"]
    assert len(steps) == 5 and "barren" not in record["reason"], record["reason"]
    for step, previous in zip(steps, [None, *steps[:-1]], strict=False):
        plan = schedule(paper.planner, step["stage_step"])
        assert step["count"] == plan.count and step["radius"] == pytest.approx(plan.radius)
        guided = step["stage_step"] > 0 and previous is not None and previous["feasible"] > 0
        expected = math.degrees(plan.theta) if guided else 180.0
        assert step["theta_deg"] == pytest.approx(expected), step["index"]
        assert not step["outcome"].startswith("held")
    assert [s["stage_step"] for s in steps][:2] == [0, 1] and steps[1]["count"] == 6  # 8 -> 6 -> 4 -> 4 -> 3


async def test_in_the_paper_preset_barren_steps_end_nothing_and_leave_no_guidance(tmp_path):
    # Nothing is feasible (every target clipped into a box 2.8 m away): the preset keeps sampling, unguided, with
    # t' advancing, until the step budget ends the episode.
    """In the paper preset barren steps end nothing and leave no guidance. Slow: every service as its own
    process under ag up's supervisor, an episode through them (configs/paper.toml)."""
    extra = (
        "planner.sample_box_min=[2.0, 2.0, 0.8]",
        "planner.sample_box_max=[2.1, 2.1, 0.9]",
        "twin.min_prefix_waypoints=1000",
        "planner.max_steps=8",
    )
    async with running_system(tmp_path, *extra, config_file="paper.toml") as (_, client, _):
        record = await run_episode(client, {"task": "sponge_stacking", "seed": 2})
    assert record["status"] == "failed" and record["reason"].startswith("step limit of 8"), record["reason"]
    steps = record["steps"]
    assert [s["outcome"] for s in steps] == ["no feasible candidate"] * 8
    assert [s["stage_step"] for s in steps] == list(range(8))
    assert all(s["theta_deg"] == 180.0 for s in steps)
