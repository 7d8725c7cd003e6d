"""Cost before and during a run. ``ag bench tasks --estimate``: a run's calls, tokens and cost per evaluator before
anything starts, from the protocol's calls per step, the step budgets (or the steps a store measured), the tokens
per call (configured, or what the response cache recorded from a real local server) and the price table.
``ag bench tasks --max-cost-usd``: a run against a cell of real services (in this process) that stops at its
budget."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path
from typing import Any

import pytest

from services.cli.bench.estimate import tokens_per_call
from services.cli.main import main as ag_main
from services.control.records import EpisodeRecord, StepRecord
from services.control.store import EpisodeStore
from services.evaluator.providers import OpenAIProvider
from services.evaluator.service import EvaluatorService
from services.executor.service import ExecutorService
from services.fusion.service import FusionService
from services.render.service import RenderService
from services.twin.service import TwinService
from shared import tasks
from shared.config import PROJECT_ROOT
from shared.settings.evaluator import OpenAIEvaluatorConfig
from shared.settings.project import load_project_config

from .test_evaluator_openai import question
from .test_vlm_servers import PRICE, table
from .vlm_servers import OpenAIChat

BUDGET = tasks.load_task("sponge_stacking").max_steps


def config_file(tmp_path: Path, evaluator: dict[str, Any]) -> Path:
    lines = ["", "[[evaluators]]"]
    for key, value in evaluator.items():
        if isinstance(value, dict):
            value = "{ " + ", ".join(f"{k} = {json.dumps(v)}" for k, v in value.items()) + " }"
        else:
            value = json.dumps(value)
        lines.append(f"{key} = {value}")
    path = tmp_path / "estimate.toml"
    path.write_text((PROJECT_ROOT / "configs" / "default.toml").read_text() + "\n".join(lines) + "\n")
    return path


def paid(tmp_path: Path, **settings: Any) -> dict[str, Any]:
    return {
        "name": "paid",
        "provider": "openai",
        "base_url": "http://127.0.0.1:9/v1",
        "model": "test-vlm",
        "cache_dir": str(tmp_path / "cache"),
        "price": PRICE,
        **settings,
    }


def estimate(capsys, path: Path, out: Path, *extra: str) -> dict[str, Any]:
    argv = ["bench", "tasks", "--tasks", "sponge_stacking", "--episodes", "3", "--estimate", "--json"]
    code = ag_main([*argv, "--config", str(path), "--out", str(out), *extra])
    stdout, stderr = capsys.readouterr()
    assert code == 0, stderr
    return json.loads(stdout)


def test_the_estimate_multiplies_the_protocol_the_budgets_the_tokens_and_the_price(tmp_path, capsys):
    tokens = {"prompt": 1500, "completion": 300}
    path = config_file(tmp_path, paid(tmp_path, tokens_per_call=tokens))
    out = tmp_path / "run"
    rows = estimate(capsys, path, out, "--variants", "full", "--evaluators", "paid,oracle")
    row = rows["paid"]
    assert set(row) >= {"calls", "input_tokens", "output_tokens", "cost_usd", "cost_usd_upper"}
    calls = 3 * BUDGET * 9  # 8 views ranked, the speculated assessment
    assert row["calls"] == calls and row["calls_upper"] == 3 * BUDGET * 10  # every speculation missed
    assert (row["input_tokens"], row["output_tokens"]) == (calls * 1500, calls * 300)
    assert row["cost_usd"] == pytest.approx((calls * 1500 * 2.0 + calls * 300 * 8.0) / 1e6, abs=1e-4)
    assert row["cost_usd_upper"] == pytest.approx(row["cost_usd"] * 10 / 9, abs=1e-4)
    assert row["tokens_from"] == "config" and row["steps_from"] == ["budget"]
    assert rows["oracle"]["calls"] == calls and rows["oracle"]["cost_usd"] == 0.0
    assert not out.exists()  # nothing started, nothing written


def test_the_expected_steps_are_what_a_store_measured_and_the_variants_ask_their_own_calls(tmp_path, capsys):
    out = tmp_path / "run"
    with EpisodeStore(out / "episodes.sqlite") as store:
        for k, steps in enumerate((10, 20)):
            record = EpisodeRecord(
                id=f"ep{k}",
                task="sponge_stacking",
                instruction="stack",
                seed=k,
                variant="full",
                evaluators=["oracle"],
                backend="sim",
                status="failed",
                created_at=time.time(),
            )
            store.save_episode(record)
            for index in range(steps):
                store.save_step(
                    record.id,
                    StepRecord(
                        index=index, stage=0, stage_name="grasp", stage_step=index, count=8, radius=0.1,
                        theta_deg=90.0, version=index,
                    ),
                )  # fmt: skip
    path = config_file(tmp_path, paid(tmp_path, tokens_per_call={"prompt": 1000, "completion": 100}))
    rows = estimate(capsys, path, out, "--variants", "full,mvecw,pivot", "--evaluators", "paid")
    row = rows["paid"]
    # full: 3 episodes at the measured 15 steps, 9 calls each; mvecw: one view a step; pivot: 3 rounds a step.
    assert row["calls"] == 3 * 15 * 9 + 3 * BUDGET * 1 + 3 * BUDGET * 3
    assert row["calls_upper"] == 3 * BUDGET * 10 + 3 * BUDGET * 1 + 3 * BUDGET * 3
    assert row["steps_from"] == sorted(["budget", str(out / "episodes.sqlite")])


async def test_without_configured_tokens_the_estimate_takes_what_the_cache_recorded(tmp_path):
    server = OpenAIChat()
    await server.start()
    recording = table(server, tmp_path, cache="readwrite")
    provider = OpenAIProvider(OpenAIEvaluatorConfig.model_validate(recording))
    await provider.start()
    try:
        replies = [await provider.assess(question(kind="view", views=(v,), step=v)) for v in (1, 4)]
    finally:
        await provider.stop()
        await server.stop()
    measured = tokens_per_call(OpenAIEvaluatorConfig.model_validate(recording))
    assert measured is not None and measured.source.startswith("cache (2 calls")
    assert measured.prompt == pytest.approx(sum(r.usage.prompt_tokens for r in replies) / 2)
    assert measured.completion == pytest.approx(sum(r.usage.completion_tokens for r in replies) / 2)


def test_unknown_tokens_leave_the_cost_unknown_and_say_how_to_know_it(tmp_path, capsys):
    path = config_file(tmp_path, paid(tmp_path))
    code = ag_main(
        ["bench", "tasks", "--tasks", "sponge_stacking", "--episodes", "1", "--evaluators", "paid", "--estimate",
         "--config", str(path), "--out", str(tmp_path / "run")]
    )  # fmt: skip
    stdout, _ = capsys.readouterr()
    assert code == 0
    assert (
        f"paid: {BUDGET * 9} calls (at most {BUDGET * 10}), tokens per call unknown (set tokens_per_call"
        in stdout
    )
    assert "cost unknown, at most unknown" in stdout


async def test_a_run_with_a_cost_budget_stops_starting_episodes_once_it_is_spent(
    start_service, endpoint, tmp_path, secret
):
    server = OpenAIChat()
    await server.start()
    try:
        path = config_file(tmp_path, table(server, tmp_path, name="paid", timeout_s=30.0))
        overrides = [f'zenoh.connect=["{endpoint}"]', "zenoh.listen=[]", "planner.max_steps=3", "render.width=320",
                     "render.height=240"]  # fmt: skip
        project, _ = load_project_config(path, overrides)
        for service, instance in (
            (TwinService, "main"),
            (RenderService, "w0"),
            (EvaluatorService, "oracle"),  # configs/default.toml's, which the cell must serve too
            (EvaluatorService, "paid"),
            (FusionService, "main"),
            (ExecutorService, "main"),
        ):
            await start_service(service, instance, project)
        out = tmp_path / "run"
        argv = ["bench", "tasks", "--tasks", "sponge_stacking", "--variants", "full", "--episodes", "2",
                "--evaluators", "paid", "--workers", "0", "--join", project.cell, "--max-cost-usd", "0.01",
                "--config", str(path), "--out", str(out), "--json"]  # fmt: skip
        for override in overrides:
            argv += ["--set", override]
        code = await asyncio.to_thread(ag_main, argv)  # the command's own event loop, beside the cell's
    finally:
        await server.stop()
    assert code == 0
    results = json.loads((out / "results.json").read_text())
    assert results["run"]["stopped"].startswith("run cost budget of 0.01 USD reached (")
    assert results["run"]["stopped"].endswith("USD spent): 1 episodes not started")
    with EpisodeStore.existing(out / "episodes.sqlite") as store:
        (record,) = store.list()
        assert record.status == "failed" and record.reason.startswith("cost budget of 0.01 USD reached")
        assert store.step_count(record.id) == 1 and record.cost_usd >= 0.01
