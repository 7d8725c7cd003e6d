"""The ``ag`` command end to end: ``ag demo`` runs a real episode across processes and exits 0 on success;
``ag up`` serves the REST API (bad requests get 4xx naming the field), runs an episode, and on SIGINT stops every
child it started (no orphans). Those run the command as a user does and are in the slow tier; the checks of what a
command hands the services, without running it, are in the fast one."""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from services.cli.bench.latency import oracle_settings, service_overrides
from services.control.store import EpisodeStore
from shared.settings.project import load_project_config

from .conftest import free_port, subprocess_env

AG = [sys.executable, "-m", "services.cli"]


def _overrides(tmp_path: Path) -> list[str]:
    hub = free_port()
    return [
        "--set",
        f'zenoh.connect=["tcp/127.0.0.1:{hub}"]',
        "--set",
        f'control.store="{tmp_path}/episodes.sqlite"',
        "--set",
        "render.workers=2",
    ]


def _children(pid: int) -> set[int]:
    found: set[int] = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            found |= {int(c) for c in (task / "children").read_text().split()}
        except OSError:
            continue
    return found


def _descendants(pid: int) -> set[int]:
    """Every process under ``pid``: ag up's services are its children, or the fork server's (forkserver.py)."""
    found = _children(pid)
    for child in list(found):
        found |= _descendants(child)
    return found


def _services(pid: int) -> set[int]:
    """The service processes under ``pid`` (the fork server itself is not one)."""
    return {d for d in _descendants(pid) if "services.cli.forkserver" not in _cmdline(d)}


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


@pytest.mark.slow
def test_ag_demo_runs_one_episode_and_exits_0_on_success(tmp_path):
    """``ag demo`` starts the system, runs one episode and exits 0 on success, one line per step. Slow: the ag
    console command as a user runs it, a fresh interpreter importing the whole stack (ag demo), and a whole
    episode."""
    port = free_port()
    result = subprocess.run(
        [*AG, "demo", "--task", "sponge_stacking", "--seed", "2", "--port", str(port), *_overrides(tmp_path)],
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    steps = [line for line in result.stdout.splitlines() if line.startswith("step ")]
    assert len(steps) >= 3
    assert all("feasible" in s and "chosen" in s and " s |" in s for s in steps)
    last = result.stdout.splitlines()[-1]
    assert "succeeded" in last
    assert (
        "backend sim (simulated world)" in last and "oracle (oracle, not a VLM)" in last
    )  # what actually ran


def _ag_up(tmp_path: Path) -> tuple[subprocess.Popen[str], int]:
    """``ag up`` on free ports, returned once it says it is up."""
    port = free_port()
    process = subprocess.Popen(
        [*AG, "up", "--port", str(port), *_overrides(tmp_path)],
        env=subprocess_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.monotonic() + 120
    assert process.stdout is not None
    for line in process.stdout:
        if "is up" in line:
            return process, port
        if time.monotonic() > deadline:
            break
    process.kill()
    raise AssertionError("ag up never became ready")


@pytest.mark.slow
def test_ag_up_serves_rest_refuses_bad_input_and_stops_every_child(tmp_path):
    """``ag up`` serves REST with every service up, refuses bad input and stops every child on SIGTERM. Slow:
    the ag console command as a user runs it, a fresh interpreter importing the whole stack (ag up), with
    every service as its own process."""
    process, port = _ag_up(tmp_path)
    children: set[int] = set()
    try:
        services = _services(process.pid)
        # twin, executor, the sim perception source, 2 render, oracle, fusion, control; each shows its command
        commands = sorted(_cmdline(pid).split(" -m ")[-1].split()[0] for pid in services)
        assert commands == sorted(
            f"services.{s}"
            for s in ("twin", "executor", "perception", "render", "render", "evaluator", "fusion", "control")
        ), commands
        children = _descendants(process.pid)
        client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30)

        health = client.get("/health").json()
        assert health["ok"], health
        assert {i["service"] for i in health["instances"]} == {
            "twin",
            "render",
            "evaluator",
            "fusion",
            "executor",
            "control",
            "perception",
        }

        bad = [
            ({}, "task"),
            ({"task": "nope"}, "task: unknown task 'nope'"),
            ({"task": "sponge_stacking", "seed": "x"}, "seed"),
            ({"task": "sponge_stacking", "evaluators": ["gpt9"]}, "evaluators"),
            ({"task": "sponge_stacking", "variant": "best"}, "variant"),
            ({"task": "sponge_stacking", "backend": "rtde"}, "backend"),
            ({"task": "sponge_stacking", "colour": "red"}, "colour"),
        ]
        for body, expected in bad:
            response = client.post("/episodes", json=body)
            assert 400 <= response.status_code < 500, (body, response.text)
            assert expected in response.json()["detail"], (body, response.text)
        assert (
            client.post(
                "/episodes", content=b"{not json", headers={"content-type": "application/json"}
            ).status_code
            == 422
        )
        assert client.get("/episodes/nope").status_code == 404
        assert client.post("/episodes/nope/abort").status_code == 404

        started = client.post("/episodes", json={"task": "sponge_stacking", "seed": 2})
        assert started.status_code == 201
        episode = started.json()["id"]
        assert client.post("/episodes", json={"task": "sponge_stacking"}).status_code == 409  # one at a time
        deadline = time.monotonic() + 150
        while True:  # polls the episode (its steps take seconds), with a deadline
            record = client.get(f"/episodes/{episode}").json()
            if record["status"] not in ("pending", "running"):
                break
            assert time.monotonic() < deadline, f"episode {episode} still {record['status']}"
            time.sleep(0.25)
        assert record["status"] == "succeeded", record["reason"]
        assert record["steps"] >= 1 and record["last_step"]["proposed"] >= 1
        first = client.get(f"/episodes/{episode}/steps/0").json()
        assert first["candidates"] and first["index"] == 0
        listed = client.get("/episodes", params={"status": "succeeded"}).json()
        assert [e["id"] for e in listed] == [episode]
    finally:
        process.send_signal(signal.SIGINT)
        try:
            code = process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
            code = process.wait()
    assert code == 0
    # No grace period: ag up exits only after it waited for every child (Supervisor.stop), so none may be left.
    orphans = [pid for pid in children if Path(f"/proc/{pid}").exists() and "zombie" not in _state(pid)]
    assert not orphans, f"children still running after ag up stopped: {orphans}"


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/status").read_text().lower()
    except OSError:
        return "zombie"


@pytest.mark.slow
def test_ag_up_with_a_bad_config_starts_nothing(tmp_path):
    """``ag up`` with a config that does not validate exits 2 naming the file and the key, and starts nothing.
    Slow: the ag console command as a user runs it, a fresh interpreter importing the whole stack."""
    path = tmp_path / "bad.toml"
    path.write_text(
        '[[evaluators]]\nname = "o"\nprovider = "oracle"\n[fusion]\nweights = [0.5, 0.5, 0.5, 0.5]\n'
    )
    result = subprocess.run(
        [*AG, "up", "--config", str(path)], env=subprocess_env(), capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 2
    assert (
        str(path) in result.stderr and "fusion.weights" in result.stderr and "summing to 1" in result.stderr
    )


@pytest.mark.slow
def test_ag_tasks_lists_the_tasks():
    """``ag tasks`` lists the task files. Slow: the ag console command as a user runs it, a fresh interpreter
    importing the whole stack."""
    result = subprocess.run([*AG, "tasks"], env=subprocess_env(), capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and "sponge_stacking" in result.stdout


@pytest.mark.slow
def test_orphans_are_impossible_even_if_ag_is_killed(tmp_path):
    """The services ``ag up`` started end by themselves when ``ag`` is killed (SIGKILL): no orphans. Slow: the
    ag console command as a user runs it, a fresh interpreter importing the whole stack (ag up), then waiting
    for its children to notice."""
    process, _ = _ag_up(tmp_path)
    children = _descendants(process.pid)
    assert len(_services(process.pid)) == 8
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        alive = [pid for pid in children if Path(f"/proc/{pid}").exists() and "zombie" not in _state(pid)]
        if not alive:
            break
        time.sleep(0.2)
    assert not alive, f"children outlived a killed ag: {alive}"


@pytest.mark.parametrize(
    ("command", "named"),
    [
        pytest.param(["bench", "tasks", "--tasks", "nosuch"], "nosuch", id="bench-tasks-unknown-task"),
        pytest.param(
            ["bench", "render", "--config", "/nonexistent.toml"],
            "/nonexistent.toml",
            id="bench-render-no-config",
        ),
        pytest.param(["bench", "latency", "--task", "nosuch"], "nosuch", id="bench-latency-unknown-task"),
        pytest.param(
            ["bench", "latency", "--noise", "0.5", "--evaluators-from", "configs/study.toml"],
            "--evaluators-from",
            id="bench-latency-two-noise-sources",
        ),
        pytest.param(
            ["bench", "latency", "--set", "fusion.speculate_sets=2", "--set", 'fusion.unused_views="lazy"'],
            "speculate_sets",
            id="bench-latency-speculated-sets-with-lazy",
        ),
        pytest.param(["export", "nosuch"], "nosuch", id="export-unknown-episode"),
        pytest.param(["replay", "nosuch"], "nosuch", id="replay-unknown-episode"),
        pytest.param(["refine", "--episodes", "nosuch"], "nosuch", id="refine-unknown-episode"),
        pytest.param(["check-tasks", "--task", "nosuch"], "nosuch", id="check-tasks-unknown-task"),
        pytest.param(["demo", "--task", "nosuch"], "nosuch", id="demo-unknown-task"),
        pytest.param(["real2sim", "/nonexistent.toml"], "/nonexistent.toml", id="real2sim-no-file"),
        pytest.param(
            ["home", "--task", "sponge_stacking", "--seed", "0"], "executor.rtde.host", id="home-no-robot"
        ),
        pytest.param(["vlm", "probe", "--evaluator", "nosuch"], "nosuch", id="vlm-probe-unknown-evaluator"),
        pytest.param(["vlm", "probe", "--evaluator", "oracle"], "not a VLM", id="vlm-probe-not-a-vlm"),
        pytest.param(["nosuch"], "nosuch", id="unknown-command"),
    ],
)
@pytest.mark.slow
def test_bad_input_exits_2_with_one_line_naming_it_and_no_traceback(tmp_path, command, named):
    """Every command's bad input exits 2 with one line naming it, never a traceback. Slow: the ag console
    command as a user runs it, a fresh interpreter importing the whole stack, once per command."""
    # An empty store exists, so an unknown episode is the error (not a missing store).
    store = tmp_path / "episodes.sqlite"
    EpisodeStore(store).close()
    setting = [] if command[0] in ("nosuch", "real2sim") else ["--set", f'control.store="{store}"']
    result = subprocess.run(
        [*AG, *command, *setting], env=subprocess_env(), capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 2, result.stdout + result.stderr
    assert named in result.stderr and "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) <= 2, result.stderr  # the error line (argparse adds its usage line before its own)


@pytest.mark.slow
@pytest.mark.parametrize(
    "command",
    [["up"], ["demo"], ["bench", "tasks"], ["replay"], ["export"], ["home"], ["fake-ur"], ["vlm", "probe"]],
)
def test_every_command_has_help_naming_config_and_set(command):
    """Every command's ``--help`` names ``--config`` and ``--set``. Slow: the ag console command as a user
    runs it, a fresh interpreter importing the whole stack, once per command."""
    result = subprocess.run(
        [*AG, *command, "--help"], env=subprocess_env(), capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0 and "--config" in result.stdout and "--set" in result.stdout, result.stdout


def test_bench_latency_takes_its_oracles_perception_from_a_config(tmp_path):
    """``--evaluators-from`` gives the bench's oracles the config's noise and perception model (and nothing else
    of it): the tables the bench passes to the services load back as the same settings."""
    study, _ = load_project_config("configs/study.toml")
    args = argparse.Namespace(evaluators_from="configs/study.toml", noise=None)
    settings = oracle_settings(args)
    overrides = service_overrides(3, 1.0, 2, tmp_path / "s.sqlite", Path("configs/views.toml"), 8, settings)
    config, _ = load_project_config(None, overrides)
    assert [e.name for e in config.evaluators] == ["o1", "o2", "o3"]
    for k, oracle in enumerate(config.evaluators, start=1):
        assert (
            oracle.noise == study.evaluators[0].noise == 0.5 and oracle.seed == k and oracle.latency_s == 1.0
        )
        assert oracle.perception == study.evaluators[0].perception
        assert (oracle.correlation_m, oracle.fresh) == (study.evaluators[0].correlation_m, 0.0)
    assert oracle_settings(argparse.Namespace(evaluators_from=None, noise=None)) == {"noise": 1.0}
