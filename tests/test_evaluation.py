"""The evaluation harness: Wilson intervals, a tiny benchmark over real service processes whose tables match its
store, failure categories from records, replay reproducing recorded decisions (one evaluator, and three that
disagree), runs that report only their own episodes and repeat themselves exactly, and offline refinement."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import tomllib

import pytest

from services.cli import report
from services.cli.refine import refine_weights, samples, write_outputs
from services.control.records import EpisodeRecord, StepRecord, decisions
from services.control.store import EpisodeStore
from services.evaluator import prompts
from shared import tasks
from shared.config import PROJECT_ROOT

from .conftest import subprocess_env
from .test_evaluator_openai import KEY_ENV, ChatServer, Reply, evaluator

AG = [sys.executable, "-m", "services.cli"]
ACTIVE_TEMPLATE = PROJECT_ROOT / "configs" / "prompts" / "structured-v4.toml"
NOISY = 'evaluators=[{name = "oracle", provider = "oracle", seed = 3, noise = 0.8}]'
# Three oracles perceiving with independent noise: their scores disagree, so σ_v > 0 (paper Eq. 7) in every view.
TRIO = (
    "evaluators=["
    + ", ".join(f'{{name = "o{k}", provider = "oracle", seed = {k}, noise = 1.0}}' for k in (1, 2, 3))
    + "]"
)


@pytest.mark.parametrize(
    ("successes", "trials", "low", "high"),
    [
        pytest.param(0, 10, 0.0, 0.2775, id="0/10"),
        pytest.param(1, 10, 0.0179, 0.4042, id="1/10"),
        pytest.param(5, 10, 0.2366, 0.7634, id="5/10"),
        pytest.param(10, 10, 0.7225, 1.0, id="10/10"),
    ],
)
def test_wilson_interval_matches_published_values(successes, trials, low, high):
    assert report.wilson(successes, trials) == pytest.approx((low, high), abs=5e-4)


def _record(status: str, reason: str, steps: list[StepRecord] | None = None, **extra) -> EpisodeRecord:
    return EpisodeRecord(
        id="e",
        task="sponge_stacking",
        instruction="i",
        seed=0,
        variant="full",
        evaluators=["oracle"],
        backend="sim",
        status=status,
        reason=reason,
        created_at=0.0,
        steps=steps or [],
        **extra,
    )


def _step(index: int, validation_ok: bool = True, reason: str = "ok") -> StepRecord:
    return StepRecord(
        index=index, stage=0, stage_name="grasp", stage_step=index, count=3, radius=0.1, theta_deg=30, version=index,
        validation={"ok": validation_ok, "reason": reason},
    )  # fmt: skip


def test_a_missed_grasps_let_go_is_a_decision_for_what_it_corrected_not_for_its_times():
    """Two runs of one seeded episode that let go of a missed grasp alike are the same decisions, however long the
    re-registration took and whatever the twin's version numbers; a different correction is a different one."""

    def missed(corrected_m: float, twin_ms: float, version: int) -> StepRecord:
        step = _step(3)
        step.execution = {
            "ok": False,
            "missed_grasp": True,
            "let_go": {
                "corrections": [{"body": "blue_tape", "position_m": corrected_m, "tipped": True}],
                "twin_ms": twin_ms,
                "waited_ms": twin_ms / 10,
                "from_version": version,
                "to_version": version + 1,
            },
        }
        return step

    assert decisions([missed(0.06, 123.1, 401)]) == decisions([missed(0.06, 64.0, 471)])
    assert decisions([missed(0.06, 64.0, 471)]) != decisions([missed(0.05, 64.0, 471)])


@pytest.mark.parametrize(
    ("reason", "steps", "category"),
    [
        pytest.param(
            "executor stopped the episode: divergence from the twin: TCP 30 mm",
            [],
            "divergence",
            id="divergence",
        ),
        pytest.param(
            "6 barren steps in a row: no feasible candidate",
            [],
            "candidate generation — nothing feasible",
            id="nothing-feasible",
        ),
        pytest.param(
            "6 barren steps in a row: no decision: 0 of 1 evaluators",
            [],
            "evaluator assessment",
            id="no-decision",
        ),
        pytest.param(
            "the evaluators signalled completion but the task is not achieved: offset 30 mm",
            [],
            "evaluator assessment",
            id="wrong-completion",
        ),
        pytest.param("RemoteError: ag/c0/twin/main/filter: stale_version", [], "twin/scene", id="twin"),
        pytest.param(
            "aborted: RemoteError: ag/c0/executor/main/execute: unsafe: segment turns the tool 128 deg",
            [],
            "execution — refused by the executor",
            id="executor-refused",
        ),
        pytest.param(
            "step limit of 80 reached",
            [_step(0), _step(1, False, "dropped:yellow_sponge")],
            "dropped object",
            id="dropped",
        ),
        pytest.param(
            "step limit of 80 reached",
            [_step(i, i % 2 == 0, "collision:table@3") for i in range(10)],
            "execution — validation rejected",
            id="rejected",
        ),
        pytest.param(
            "step limit of 80 reached", [_step(i) for i in range(10)], "step limit", id="step-limit"
        ),
    ],
)
def test_failed_episodes_are_categorized_from_their_own_records(reason, steps, category):
    assert report.categorize(_record("failed", reason, steps))[0] == category


@pytest.fixture(scope="module")
def tiny_benchmark(tmp_path_factory):
    """2 tasks x 2 episodes x 2 variants on two cells of real service processes, with a noisy oracle."""
    out = tmp_path_factory.mktemp("bench")
    # Two tasks, and a step budget some of their episodes need more than (with this noisy oracle they took 13 to
    # 48 steps), so that both outcomes occur.
    names = ["sponge_stacking", "slipper_arrangement"]
    assert set(names) <= set(tasks.task_names())
    started = time.monotonic()
    result = subprocess.run(
        [*AG, "bench", "tasks", "--tasks", ",".join(names), "--variants", "full,mvecw", "--episodes", "2",
         "--workers", "2", "--no-render", "--json", "--out", str(out), "--set", NOISY, "--set", "planner.max_steps=21"],
        env=subprocess_env(), capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    return out, json.loads(result.stdout.splitlines()[-1]), result.stderr, time.monotonic() - started


@pytest.mark.slow
@pytest.mark.xdist_group("tiny-benchmark")  # one worker builds the module fixture once
def test_the_tiny_benchmark_tables_match_the_episodes_in_its_store(tiny_benchmark):
    """``ag bench tasks`` on two cells: the report's tables, results.json and --json match the episodes in its
    store. Slow: ag bench tasks end to end (the module's tiny benchmark: 8 episodes on two cells of service
    processes)."""
    out, document, stderr, _ = tiny_benchmark
    with EpisodeStore.existing(out / "episodes.sqlite") as store:
        records = [store.require(r.id) for r in store.list(limit=1000)]
    assert len(records) == 8 and all(r.status in ("succeeded", "failed") for r in records)
    for row in document["results"]:
        mine = [r for r in records if r.task == row["task"] and r.variant == row["variant"]]
        assert row["episodes"] == len(mine) == 2
        assert row["successes"] == sum(r.status == "succeeded" for r in mine)
        assert row["evaluators"] == "oracle"
    assert {r.seed for r in records} == {0, 1}
    markdown = (out / "report.md").read_text()
    assert "Simulation results" in markdown and "oracle" in markdown
    for row in document["results"]:
        assert f"{row['successes']}/{row['episodes']}" in markdown
    for plot in ("success_by_task_variant.png", "heatmap_fig3.png"):
        assert (out / plot).read_bytes().startswith(b"\x89PNG")
    assert "4/8 episodes" in stderr and "8/8 episodes" in stderr  # the progress bar
    # The run's wall time, the load it ran under and where its steps' time went, as --json and results.json say.
    run = document["run"]
    assert run["wall_s"] >= run["episodes_s"] > 0 and len(run["load_average_end"]) == 3
    stages = document["step_breakdown"]
    assert {"propose", "filter", "rank", "assess", "oracle", "validate", "execute", "hops", "total"} <= set(
        stages
    )
    assert json.loads((out / "results.json").read_text())["step_breakdown"] == stages
    assert "## Where a step's time goes" in markdown


@pytest.mark.slow
@pytest.mark.xdist_group("tiny-benchmark")  # one worker builds the module fixture once
def test_replaying_a_recorded_episode_with_its_evaluator_reproduces_every_decision(tiny_benchmark):
    """``ag replay`` of a recorded episode with its evaluator reproduces every decision. Slow: needs the
    module's tiny benchmark (ag bench tasks on two cells), and replays through the CLI."""
    out, _, _, _ = tiny_benchmark
    with EpisodeStore.existing(out / "episodes.sqlite") as store:
        ids = [r.id for r in store.list(limit=1000) if r.variant == "full"]
    for episode in ids:
        result = subprocess.run(
            [*AG, "replay", episode, "--evaluator", "oracle", "--store", str(out / "episodes.sqlite"), "--set", NOISY, "--json"],
            env=subprocess_env(), capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert result.returncode == 0, result.stderr
        replay = json.loads(result.stdout)
        assert replay["decisions"] >= 1 and replay["differing"] == 0, replay
    other = subprocess.run(
        [*AG, "replay", ids[0], "--evaluator", "oracle", "--store", str(out / "episodes.sqlite"),
         "--set", 'evaluators=[{name = "oracle", provider = "oracle", seed = 99, noise = 2.5}]', "--json"],
        env=subprocess_env(), capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert json.loads(other.stdout)["differing"] >= 1  # another evaluator does decide differently


@pytest.mark.slow
@pytest.mark.xdist_group("tiny-benchmark")  # one worker builds the module fixture once
async def test_refinement_fits_weights_and_a_meta_evaluator_writes_a_new_template_version(
    tiny_benchmark, tmp_path, monkeypatch
):
    """``ag refine`` fits criterion weights to the benchmark's outcomes and a meta-evaluator writes a template
    version. Slow: needs the module's tiny benchmark (ag bench tasks on two cells)."""
    out, _, _, _ = tiny_benchmark
    with EpisodeStore.existing(out / "episodes.sqlite") as store:
        records = [store.require(r.id) for r in store.list(limit=1000)]
    data = samples(records)
    assert data and all(s.scores.shape == (4,) for s in data)
    assert {s.outcome for s in data} == {0.0, 1.0}, "the tiny benchmark should have both outcomes"
    fitted = refine_weights(data, [0.25, 0.35, 0.20, 0.20])
    assert fitted["log_loss_refined"] <= fitted["log_loss_current"]
    assert sum(fitted["weights"]) == pytest.approx(1.0, abs=1e-3) and min(fitted["weights"]) >= 0

    from services.cli.refine import revise_wording
    from shared.settings.evaluator import OpenAIEvaluatorConfig

    server = ChatServer()
    await server.start()
    try:
        template = tomllib.loads(ACTIVE_TEMPLATE.read_text())
        revision = {
            k: template[k].replace("Be strict and specific", "Be strict, specific and calibrated")
            for k in ("system", "view", "assess")
        }
        server.script = [Reply(content=json.dumps({**revision, "rationale": "calibration"}))]
        monkeypatch.setenv(KEY_ENV, "sk-test-meta-0123456789")
        spec = OpenAIEvaluatorConfig.model_validate(evaluator(server, tmp_path, name="meta"))
        revised = await revise_wording(spec, template, fitted)
    finally:
        await server.stop()
    sent = json.dumps(server.seen[0].body)
    assert "mismatches" in sent and "fitted_weights" in sent
    written = write_outputs(tmp_path / "refined", fitted, "test", revised)
    weights = tomllib.loads(written[0].read_text())
    assert weights["weights"] == fitted["weights"]
    new = prompts.load_template(tmp_path / "refined", "structured-v4-refined-test", "structured")
    assert "calibrated" in new.system.template and new.version == "structured-v4-refined-test"
    # The active prompt and weights are untouched.
    assert "calibrated" not in ACTIVE_TEMPLATE.read_text()


@pytest.fixture(scope="module")
def two_runs_of_a_trio(tmp_path_factory):
    """The same seeded 2-episode run twice into one folder, with three disagreeing oracles, short episodes."""
    out = tmp_path_factory.mktemp("trio")
    command = [*AG, "bench", "tasks", "--tasks", "sponge_stacking,waste_sorting", "--episodes", "1", "--seed", "5",
               "--workers", "2", "--no-render", "--json", "--out", str(out), "--set", TRIO,
               "--set", "planner.max_steps=8"]  # fmt: skip
    documents = []
    for _ in range(2):
        result = subprocess.run(command, env=subprocess_env(), capture_output=True, text=True, timeout=600)
        assert result.returncode == 0, result.stderr[-3000:]
        documents.append(json.loads(result.stdout.splitlines()[-1]))
    return out, documents


def _steps_of(store: EpisodeStore, run: str) -> dict[tuple[str, int], list[tuple[int | None, str]]]:
    """(task, seed) -> every step's choice and outcome, for the episodes of one run."""
    return {
        (r.task, r.seed): [(s.chosen, s.outcome) for s in r.steps]
        for r in (store.require(e.id) for e in store.list(limit=100) if e.run == run)
    }


@pytest.mark.slow
@pytest.mark.xdist_group("trio-runs")  # one worker builds the module fixture once
def test_each_run_reports_its_own_episodes_and_a_seeded_run_repeats_itself(two_runs_of_a_trio):
    """Two runs into one store each report only their own episodes, and the seeded run repeats its outcomes.
    Slow: ag bench tasks twice end to end (three evaluators, two cells)."""
    out, (first, second) = two_runs_of_a_trio
    assert first["run"]["run"] != second["run"]["run"]
    for document in (first, second):
        assert document["episodes"] == 2  # the second run's report does not count the first run's episodes
        assert sum(row["episodes"] for row in document["results"]) == 2
    with EpisodeStore.existing(out / "episodes.sqlite") as store:
        assert len(store.list(limit=100)) == 4
        once, again = _steps_of(store, first["run"]["run"]), _steps_of(store, second["run"]["run"])
    assert once == again and len(once) == 2 and all(once.values())


@pytest.mark.slow
@pytest.mark.xdist_group("trio-runs")  # one worker builds the module fixture once
def test_replay_with_three_disagreeing_evaluators_reproduces_every_decision(two_runs_of_a_trio):
    """Replaying with three disagreeing evaluators reproduces every fused decision (sigma_v included). Slow:
    needs two ag bench tasks runs end to end."""
    out, (first, _) = two_runs_of_a_trio
    with EpisodeStore.existing(out / "episodes.sqlite") as store:
        ids = [r.id for r in store.list(limit=100) if r.run == first["run"]["run"]]
    sigmas = []
    for episode in ids:
        result = subprocess.run(
            [*AG, "replay", episode, "--store", str(out / "episodes.sqlite"), "--set", TRIO, "--json"],
            env=subprocess_env(), capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert result.returncode == 0, result.stderr
        replay = json.loads(result.stdout)
        assert replay["evaluators"] == ["o1", "o2", "o3"]
        assert replay["decisions"] >= 1 and replay["differing"] == 0, replay
        sigmas += [value for row in replay["steps"] for value in row["sigma"].values()]
    assert sigmas and min(sigmas) > 0  # the evaluators disagreed: Eq. 7's penalty was part of every decision


def _run_folder(folder, run: str, setup: str | None, statuses: list[str], config: str) -> None:
    """A run folder as ag bench tasks leaves it: a store with the run's episodes and a results.json naming it."""
    folder.mkdir(parents=True, exist_ok=True)
    with EpisodeStore(folder / "episodes.sqlite") as store:
        for k, status in enumerate(statuses):
            store.save_episode(
                _record(status, "step limit" if status == "failed" else "", run=run, setup=setup).model_copy(
                    update={"id": f"{run}-{k}", "seed": k}
                )
            )
    (folder / "results.json").write_text(json.dumps({"run": {"run": run, "config": config, "setup": setup}}))


def test_compare_reports_each_named_run_only_its_own_episodes_side_by_side(tmp_path):
    from services.cli.bench import compare

    _run_folder(
        tmp_path / "a", "run-a", "default", ["succeeded", "succeeded", "failed"], "configs/default.toml"
    )
    _run_folder(tmp_path / "b", "run-b", "paper", ["failed", "failed", "succeeded"], "configs/paper.toml")
    # A second run in b's store that nobody named: it must not be counted.
    with EpisodeStore(tmp_path / "b" / "episodes.sqlite") as store:
        store.save_episode(
            _record("succeeded", "", run="run-x", setup="paper").model_copy(update={"id": "x"})
        )
    out = tmp_path / "cmp"
    assert compare.main([str(tmp_path / "a"), f"run-b@{tmp_path / 'b'}", "--out", str(out), "--json"]) == 0
    document = json.loads((out / "results.json").read_text())
    rows = {row["setup"]: (row["successes"], row["episodes"]) for row in document["results"]}
    assert rows == {"default": (2, 3), "paper": (1, 3)}
    # The comparison names what made it and each run (docs/results.md: every artifact names commit and command).
    provenance = document["provenance"]
    assert provenance["command"].startswith("ag bench compare ") and "--out" in provenance["command"]
    assert len(provenance.get("commit") or "") == 40
    assert [r["run"] for r in provenance["runs"]] == ["run-a", "run-b"]
    markdown = (out / "report.md").read_text()
    assert "| AntiGrounding (full (default)) | 2/3 |" in markdown
    assert "| AntiGrounding (full (paper)) | 1/3 |" in markdown
    assert "| full (paper) | 1/3 [" in markdown and "| full (default) | 2/3 [" in markdown
    # The seeded episodes both runs hold are matched: none of the three ended alike.
    same = document["same_episodes"]["run 2 against run 1"]
    assert (same["matched"], same["same_outcome"]) == (3, 0) and len(same["differing"]) == 3
    assert same["differing"][0]["outcomes"][0].startswith("succeeded")
    assert "| run 2 against run 1 | 3 | 0 |" in markdown
    # A folder without a run, or a run the store does not hold, is an error naming it.
    assert compare.main([str(tmp_path / "nothing"), "--out", str(out)]) == 2
    assert compare.main([f"run-zzz@{tmp_path / 'b'}", "--out", str(out)]) == 2
