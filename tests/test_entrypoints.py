"""Every ``python -m services.<name>`` starts as a process, announces itself by liveliness, answers health, and
stops cleanly (exit 0) on SIGINT and SIGTERM; a bad config stops it before it starts, naming file and key."""

from __future__ import annotations

import asyncio
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from shared.bus import Bus
from shared.config import PROJECT_ROOT

from .conftest import SECRET, eventually, service_ready, subprocess_env

SERVICES = [
    ("twin", "main"),
    ("render", "w7"),
    ("evaluator", "oracle"),
    ("fusion", "main"),
    ("executor", "main"),
    ("control", "main"),
    ("perception", "sim"),
]


def _command(service: str, instance: str, endpoint: str, tmp_path: Path, listen: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        f"services.{service}",
        "--config",
        str(PROJECT_ROOT / "configs" / "default.toml"),
        "--instance",
        instance,
        "--set",
        f'zenoh.connect=["{endpoint}"]',
        "--set",
        f'zenoh.listen=["{listen}"]',
        "--set",
        f'control.store="{tmp_path}/episodes.sqlite"',
        "--set",
        "control.port=0",
    ]


@pytest.mark.parametrize("stop_signal", [signal.SIGINT, signal.SIGTERM], ids=["sigint", "sigterm"])
@pytest.mark.parametrize(("service", "instance"), SERVICES, ids=[s for s, _ in SERVICES])
async def test_service_announces_itself_and_stops_cleanly(
    hub: Bus, endpoint, tmp_path, service, instance, stop_signal
):
    listen = f"unixsock-stream/{tmp_path}/{service}.sock"
    process = await asyncio.create_subprocess_exec(
        *_command(service, instance, endpoint, tmp_path, listen),
        env=subprocess_env(AG_TOKEN_SECRET=SECRET),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )

    async def announced() -> bool:
        assert process.returncode is None, (await process.stdout.read()).decode()
        return (service, instance) in await hub.alive(service, timeout=0.3)

    try:
        await eventually(announced, f"{service}/{instance} announcing itself", timeout=60.0)
        health = await service_ready(hub, service, instance)  # its token, and a health answer
        assert health.service == service and health.instance == instance and health.state == "running"
        process.send_signal(stop_signal)
        code = await asyncio.wait_for(process.wait(), 20)
        output = (await process.stdout.read()).decode()
        assert code == 0, output
        assert "stopping" in output
        assert (
            "pybullet build time" not in output
        )  # shared.sim.bullet keeps PyBullet's banner out of the logs
    finally:
        if process.returncode is None:
            process.kill()
            await process.wait()


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        pytest.param(
            'cell = "c0"\n[[evaluators]]\nname = "o"\nprovider = "oracle"\n[render]\nworkers = "two"\n',
            "render.workers",
            id="wrong-type",
        ),
        pytest.param(
            '[[evaluators]]\nname = "o"\nprovider = "oracle"\n[twin]\nwaypoint_spacin = 0.01\n',
            "twin.waypoint_spacin: unknown key",
            id="typo",
        ),
        pytest.param(
            '[[evaluators]]\nname = "o"\nprovider = "gpt"\n', "evaluators.0.provider", id="bad-provider"
        ),
        pytest.param("[render\n", "not valid TOML", id="syntax"),
        pytest.param('cell = "c0"\n', "evaluators: Field required", id="missing"),
    ],
)
def test_a_bad_config_file_names_the_file_and_key_and_nothing_starts(tmp_path, content, expected):
    path = tmp_path / "bad.toml"
    path.write_text(content)
    result = subprocess.run(
        [sys.executable, "-m", "services.twin", "--config", str(path)],
        env=subprocess_env(AG_TOKEN_SECRET=SECRET),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert str(path) in result.stderr and expected in result.stderr, result.stderr


def test_twin_without_the_token_secret_refuses_to_start(tmp_path, endpoint):
    env = subprocess_env()
    env.pop("AG_TOKEN_SECRET", None)
    result = subprocess.run(
        _command("twin", "main", endpoint, tmp_path, f"unixsock-stream/{tmp_path}/t.sock"),
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "AG_TOKEN_SECRET" in result.stderr
