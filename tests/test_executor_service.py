"""The executor's own checks, in front of every backend, over real Zenoh sessions.

Here the test plays the twin: it signs grants with the shared secret, so that it can hand the executor segments the
real twin would never validate (a start far from the robot, a half turn of the tool, a path out of reach). Each is
refused before the backend moves; a small segment signed the same way still runs, and the dry run records the
timed samples it would have commanded. The sim backend's mid-segment stop and the config's validation of the rtde
section are here too (the service-level aborts run against the fake robot in ``test_executor_rtde.py``).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from services.executor import motion
from services.executor.backends import SimWorldBackend
from services.executor.service import ExecutorService
from services.twin.service import TwinService
from shared import keys, tasks, tokens
from shared.bus import Bus
from shared.config import PROJECT_ROOT
from shared.errors import ConfigError, RemoteError
from shared.geometry import interpolate_segment, quat_from_axis_angle, quat_multiply
from shared.messages import (
    BeginRequest,
    ExecuteRequest,
    FilterRequest,
    HealthRequest,
    Proposal,
    ResetRequest,
    RollbackRequest,
    Segment,
    ValidateRequest,
)
from shared.settings.executor import SimWorldConfig
from shared.settings.project import load_project_config
from tests.conftest import make_config

TIMEOUT = 30.0


async def start_episode(bus: Bus, backend: str):
    reset = await bus.request(
        keys.TWIN_RESET.key("c0", "main"),
        keys.TWIN_RESET,
        ResetRequest(episode_id="ep1", task="sponge_stacking", seed=0),
        TIMEOUT,
    )
    await bus.request(
        keys.EXEC_BEGIN.key("c0", "main"),
        keys.EXEC_BEGIN,
        BeginRequest(grant=reset.grant, scene=reset.scene, backend=backend),
        TIMEOUT,
    )
    return reset


def signed(secret: str, reset, waypoints: np.ndarray, orientations: np.ndarray) -> ExecuteRequest:
    """A grant for ``waypoints`` from the reset state, signed the way the twin signs."""
    state = reset.state
    predicted = state.model_copy(update={"version": state.version + 1})
    grant = tokens.issue(
        secret.encode(),
        kind="segment",
        cell="c0",
        episode_id="ep1",
        scene_id=reset.grant.scene_id,
        from_version=state.version,
        to_version=state.version + 1,
        state=predicted,
        segment=Segment(id=1, waypoints=waypoints, orientations=orientations),
    )
    return ExecuteRequest(validated=grant, predicted=predicted)


async def health(bus: Bus):
    return await bus.request(
        keys.health("executor").key("c0", "main"), keys.health("executor"), HealthRequest(), TIMEOUT
    )


async def execute(bus: Bus, request: ExecuteRequest):
    return await bus.request(keys.EXEC_EXECUTE.key("c0", "main"), keys.EXEC_EXECUTE, request, TIMEOUT)


@pytest.mark.parametrize("backend", ["sim", "dry-run"])
async def test_the_executors_own_limits_refuse_before_any_backend_moves(
    start_service, client_bus, secret, tmp_path: Path, endpoint: str, backend
):
    await start_service(TwinService, "main")
    project = make_config(tmp_path, endpoint, "executor.max_segment_length=1.0")
    executor = await start_service(ExecutorService, "main", project)
    reset = await start_episode(client_bus, backend)
    tcp = np.array(reset.state.tcp.position)
    down = np.array(reset.state.tcp.orientation)

    def line(start, end, end_orientation=None):
        return interpolate_segment(start, end, 0.01, down, end_orientation)

    cases = {
        "max_start_offset": line(tcp + [0.05, 0, 0], tcp + [0.08, 0, 0]),
        "max_segment_rotation_deg": line(
            tcp, tcp + [0.02, 0, 0], quat_multiply(quat_from_axis_angle((0, 0, 1), 2.7), down)
        ),
        "no IK solution": line(tcp, np.array([0.5, 0.28, 1.28])),  # inside the box, out of the arm's reach
    }
    for expected, (waypoints, orientations) in cases.items():
        with pytest.raises(RemoteError) as caught:
            await execute(client_bus, signed(secret, reset, waypoints, orientations))
        # Refused before anything moved (``refused``, not a halt): the twin may go back, the episode on.
        assert caught.value.code == "refused" and expected in caught.value.remote_message, expected
    assert executor.executed == 0 and executor.halted is None
    if backend == "dry-run":
        assert executor.backend.executed == []

    waypoints, orientations = line(tcp, tcp + [0.005, 0, -0.003])
    reply = await execute(client_bus, signed(secret, reset, waypoints, orientations))
    assert reply.ok, reply.reason
    if backend == "dry-run":
        (segment, gripper, trajectory) = executor.backend.executed[0]
        assert gripper == "none" and np.array_equal(segment.waypoints, waypoints)
        assert np.array_equal(trajectory.positions[0], waypoints[0])
        assert np.array_equal(trajectory.positions[-1], waypoints[-1])
        assert trajectory.dt == pytest.approx(1 / 125)


def test_the_sim_world_stops_mid_segment_on_stop_from_another_thread():
    """``stop()`` (what an abort and a vanished controller call) ends a running segment at the next physics step.

    The world runs faster than real time, so the segment here is long in samples: 50 000 along 3 cm.
    """
    scene = tasks.load_task("sponge_stacking").reset(0)
    backend = SimWorldBackend(SimWorldConfig())
    try:
        start = backend.begin(scene)
        tcp = np.array(start.tcp.position)
        count = 50_000
        positions = tcp + np.linspace(0.0, 1.0, count)[:, None] * np.array([0.03, 0.0, 0.0])
        trajectory = motion.Trajectory(
            dt=1 / 125,
            positions=positions,
            orientations=np.tile(start.tcp.orientation, (count, 1)),
            progress=np.linspace(0.0, 1.0, count),
        )
        segment = Segment(id=1, waypoints=positions[[0, -1]], orientations=trajectory.orientations[[0, -1]])
        threading.Timer(0.3, backend.stop).start()
        began = time.monotonic()
        observation = backend.execute(segment, "none", trajectory)
        assert time.monotonic() - began < 10.0
        assert observation.aborted and observation.aborted.startswith("abort requested")
        moved = float(np.linalg.norm(np.array(observation.tcp.position) - tcp))
        assert 0.0 < moved < 0.03 - 0.005  # stopped on the way
    finally:
        backend.close()


def test_the_rtde_section_is_validated_with_the_rest_of_the_config():
    default = PROJECT_ROOT / "configs" / "default.toml"
    with pytest.raises(ConfigError, match=r"executor\.rtde\.host"):
        load_project_config(default, ['executor.backends=["sim", "rtde"]'])
    with pytest.raises(ConfigError, match=r"executor\.rtde\.frequency_hz"):
        load_project_config(default, ["executor.rtde.frequency_hz=1000"])
    with pytest.raises(ConfigError, match=r"executor\.rtde\.watchdog_hz"):
        load_project_config(default, ["executor.rtde.watchdog_hz=2"])
    config, _ = load_project_config(PROJECT_ROOT / "configs" / "compose.toml")
    assert "rtde" in config.executor.backends and config.executor.rtde.host == "ursim"


async def test_a_refused_segment_puts_the_twin_back_where_the_robot_is(
    start_service, client_bus, tmp_path: Path, endpoint: str
):
    """The twin commits a validated segment before the robot moves; when the executor then refuses it (here its
    workspace box ends 2 cm above the TCP), the twin returns exactly to the state before, at the version the
    executor never left, and the next segment runs from there."""
    twin = await start_service(TwinService, "main")
    reset = await client_bus.request(
        keys.TWIN_RESET.key("c0", "main"),
        keys.TWIN_RESET,
        ResetRequest(episode_id="ep1", task="sponge_stacking", seed=0),
        TIMEOUT,
    )
    tcp = np.array(reset.state.tcp.position)
    project = make_config(tmp_path, endpoint, f"executor.workspace.max=[0.6, 0.4, {tcp[2] + 0.02:.4f}]")
    executor = await start_service(ExecutorService, "main", project)
    await client_bus.request(
        keys.EXEC_BEGIN.key("c0", "main"),
        keys.EXEC_BEGIN,
        BeginRequest(grant=reset.grant, scene=reset.scene),
        TIMEOUT,
    )

    async def validated(offset):
        filtered = await client_bus.request(
            keys.TWIN_FILTER.key("c0", "main"), keys.TWIN_FILTER,
            FilterRequest(episode_id="ep1", version=twin.twin.version, stage=0,
                          proposals=[Proposal(id=1, target=tuple(tcp + np.array(offset)))]),
            TIMEOUT,
        )  # fmt: skip
        segment = filtered.outcomes[0].segment
        return await client_bus.request(
            keys.TWIN_VALIDATE.key("c0", "main"), keys.TWIN_VALIDATE,
            ValidateRequest(episode_id="ep1", version=twin.twin.version, segment=segment), TIMEOUT,
        )  # fmt: skip

    up = await validated((0.0, 0.0, 0.05))  # the twin commits it: v+1
    assert up.ok and twin.twin.version == reset.state.version + 1
    with pytest.raises(RemoteError) as refused:
        await execute(client_bus, ExecuteRequest(validated=up.validated, predicted=up.state))
    assert refused.value.code == "refused" and "workspace box" in refused.value.remote_message
    assert executor.halted is None and executor.version == reset.state.version  # nothing moved
    back = await client_bus.request(
        keys.TWIN_ROLLBACK.key("c0", "main"), keys.TWIN_ROLLBACK,
        RollbackRequest(episode_id="ep1", from_version=up.state.version, to_version=reset.state.version),
        TIMEOUT,
    )  # fmt: skip
    assert back.state.version == reset.state.version == twin.twin.version
    assert tokens.state_digest(back.state) == tokens.state_digest(reset.state)  # exactly the state before
    with pytest.raises(RemoteError) as again:  # only the last commit can be undone, once
        await client_bus.request(
            keys.TWIN_ROLLBACK.key("c0", "main"), keys.TWIN_ROLLBACK,
            RollbackRequest(episode_id="ep1", from_version=up.state.version, to_version=reset.state.version),
            TIMEOUT,
        )  # fmt: skip
    assert again.value.code == "stale_version"
    sideways = await validated((0.03, 0.0, 0.0))
    assert sideways.ok and sideways.validated.from_version == reset.state.version
    reply = await execute(client_bus, ExecuteRequest(validated=sideways.validated, predicted=sideways.state))
    assert reply.ok, reply.reason
