"""The executor's rtde backend: the real ur_rtde library against the fake UR controller (``services/cli/fake_ur``).

Real parts throughout: the twin validates the segments over Zenoh, the executor service runs its rtde backend (the
ur_rtde driver process), the fake controller runs in its own process on a loopback address of its own and records
what the library commanded. Proved here: the commanded path is the validated one, at 125 Hz; forged, replayed and
out-of-box segments never reach the robot; a protective stop mid-path aborts the segment with its reason and
recovery works once a person unlocked the robot; an abort (REST or the controller's liveliness) stops the robot with
stopL; a dropped connection is reconnected; an emergency stop blocks episodes until it is released; the divergence
monitor reads the robot's actual TCP pose (and the gripper's object detection).
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from services.cli import fake_ur
from services.cli.fake_ur import FakeUR
from services.executor.robotiq import RobotiqGripper
from services.executor.service import ExecutorService
from services.twin.service import TwinService
from shared import keys, tasks
from shared.bus import Bus
from shared.config import ZenohSettings
from shared.errors import RemoteError, SafetyError
from shared.geometry import matrix_to_quat, pose_matrix, quat_angle, quat_from_yaw, slerp
from shared.messages import (
    AbortRequest,
    BeginRequest,
    ExecuteRequest,
    ExecutorResetRequest,
    FilterRequest,
    Proposal,
    ResetRequest,
    ValidateRequest,
)
from shared.sim import cell, ur5e
from tests.conftest import eventually, health, make_config

# One worker runs this module's tests one after another (``--dist loadgroup``, pyproject addopts): each starts a fake
# controller at SCHED_FIFO 70, and two or three of them beside each other on the two cores held the other tests'
# drivers (normal priority) off the CPU past the controller's 100 ms watchdog ("the robot never moved").
pytestmark = pytest.mark.xdist_group("fake-ur-controller")

SEED = 1
FAKE_PRIORITY = 70  # SCHED_FIFO of the fake controller's process
DRIVER_PRIORITY = 40  # SCHED_FIFO of the executor's driver process: below the fake's, above every other test
TIMEOUT = 30.0
DT = 1 / 125


@pytest.fixture
def scene():
    return tasks.load_task("sponge_stacking").reset(SEED)


@pytest.fixture
def fake(scene) -> Iterator[FakeUR]:
    with FakeUR.start(joints=scene.robot_joints, unlock_delay_s=0.3) as ur:
        # A real controller is a computer of its own: the fake must not be slowed by the suite's other workers (seen:
        # ur_rtde's setTcp unanswered in time while the slow tier ran beside it). As ag bench rtde raises it.
        ur.raise_priority(FAKE_PRIORITY)
        yield ur


@pytest.fixture
def rtde(tmp_path: Path, endpoint: str, secret: str, fake: FakeUR) -> Callable[..., object]:
    """The project config with the rtde backend pointed at the fake (extra ``--set`` overrides on top)."""

    def build(*extra: str):
        return make_config(
            tmp_path,
            endpoint,
            'executor.backends=["sim", "rtde", "dry-run"]',
            f'executor.rtde.host="{fake.host}"',
            # 2 shared cores: leave the freshness check room for scheduling hiccups of the test machine
            "executor.rtde.stale_after_s=0.5",
            # The driver runs at SCHED_FIFO as it does beside a real robot, below the fake controller's 70: the
            # fake shares this machine's two cores and must not be starved by it (a real controller is a computer
            # of its own). At normal priority the suite's other workers held the driver off the CPU past the
            # controller's 100 ms watchdog (1 run in 7 of the fast tier; docs/results/issue29-seventh/).
            f"executor.rtde.realtime_priority={DRIVER_PRIORITY}",
            *extra,
        )

    return build


async def reset(bus: Bus, episode: str = "ep1"):
    return await bus.request(
        keys.TWIN_RESET.key("c0", "main"),
        keys.TWIN_RESET,
        ResetRequest(episode_id=episode, task="sponge_stacking", seed=SEED),
        TIMEOUT,
    )


async def begin(bus: Bus, grant_reply, backend: str = "rtde"):
    return await bus.request(
        keys.EXEC_BEGIN.key("c0", "main"),
        keys.EXEC_BEGIN,
        BeginRequest(grant=grant_reply.grant, scene=grant_reply.scene, backend=backend),
        TIMEOUT,
    )


async def validated(bus: Bus, state, offset, episode: str = "ep1", gripper: str = "none"):
    """Filter one proposal at ``offset`` from the TCP and validate it: the twin's grant for that segment."""
    target = tuple(np.array(state.tcp.position) + np.array(offset))
    filtered = await bus.request(
        keys.TWIN_FILTER.key("c0", "main"),
        keys.TWIN_FILTER,
        FilterRequest(
            episode_id=episode, version=state.version, stage=0, proposals=[Proposal(id=1, target=target)]
        ),
        TIMEOUT,
    )
    assert filtered.outcomes[0].status == "ok", filtered.outcomes[0].reason
    reply = await bus.request(
        keys.TWIN_VALIDATE.key("c0", "main"),
        keys.TWIN_VALIDATE,
        ValidateRequest(
            episode_id=episode, version=state.version, segment=filtered.outcomes[0].segment, gripper=gripper
        ),
        TIMEOUT,
    )
    assert reply.ok, reply.reason
    return reply


async def execute(bus: Bus, reply):
    return await bus.request(
        keys.EXEC_EXECUTE.key("c0", "main"),
        keys.EXEC_EXECUTE,
        ExecuteRequest(validated=reply.validated, predicted=reply.state),
        TIMEOUT,
    )


def world_path(records: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """The commanded servoL poses (the controller's base frame, rotation vectors) in the world frame, computed
    independently of the executor's own conversion: the cell's base pose and the fake's Rodrigues formula."""
    world_base = pose_matrix(cell.ROBOT_BASE, quat_from_yaw(cell.ROBOT_BASE_YAW))
    positions, orientations = [], []
    for record in records:
        t = world_base @ fake_ur.pose_to_matrix(record["pose"])
        positions.append(t[:3, 3])
        orientations.append(matrix_to_quat(t[:3, :3]))
    return np.array(positions), np.array(orientations)


def project(point: np.ndarray, waypoints: np.ndarray) -> tuple[float, int, float]:
    best = (math.inf, 0, 0.0)
    for i in range(len(waypoints) - 1):
        span = waypoints[i + 1] - waypoints[i]
        f = min(1.0, max(0.0, float((point - waypoints[i]) @ span) / float(span @ span)))
        distance = float(np.linalg.norm(waypoints[i] + f * span - point))
        if distance < best[0] - 1e-12:
            best = (distance, i, f)
    return best


async def wait_for_servo(fake: FakeUR, count: int, running: asyncio.Task, timeout: float = 30.0) -> None:
    """Until the fake has ``count`` servoL commands, while ``running`` (the segment's execute request) goes on.

    A deadline for the robot to start moving, not a timing check: 10 s ran out once in the full suite, on two cores
    shared with the slow tier's whole systems. A segment that ended before it moved fails here with its reply."""
    deadline = asyncio.get_running_loop().time() + timeout
    while len(await asyncio.to_thread(fake.records, "servoL")) < count:
        if running.done():
            reply = running.result()
            raise AssertionError(f"the segment ended before the robot moved: ok={reply.ok}, {reply.reason!r}")
        assert asyncio.get_running_loop().time() < deadline, "the robot never moved"
        await asyncio.sleep(0.02)


async def test_the_validated_waypoints_are_servoed_exactly_at_125_hz_and_nothing_else_reaches_the_robot(
    fake, rtde, start_service, client_bus
):
    await start_service(TwinService, "main")
    executor = await start_service(ExecutorService, "main", rtde())
    first = await reset(client_bus)
    started = await begin(client_bus, first)
    assert started.backend == "rtde"
    np.testing.assert_allclose(
        started.tcp.position, first.state.tcp.position, atol=1e-5
    )  # twin: settled physics
    state = fake.state()
    np.testing.assert_allclose(state["tcp_offset"], [0, 0, ur5e.TCP_OFFSET, 0, 0, 0], atol=1e-12)
    assert state["watchdog_hz"] >= 10

    step = await validated(client_bus, first.state, (0.06, 0.03, -0.05))
    segment = step.validated.segment
    # A forged segment (one waypoint moved) never reaches the robot.
    moved = segment.waypoints.copy()
    moved[-1, 2] -= 0.05
    forged = step.model_copy(
        update={
            "validated": step.validated.model_copy(
                update={"segment": segment.model_copy(update={"waypoints": moved})}
            )
        }
    )
    with pytest.raises(RemoteError) as caught:
        await execute(client_bus, forged)
    assert caught.value.code == "bad_token"
    assert fake.records("servoL") == []

    reply = await execute(client_bus, step)
    assert reply.ok and reply.backend == "rtde", reply.reason
    # getActualTCPPose after the segment: the validated endpoint (the fake tracks perfectly)
    np.testing.assert_allclose(reply.tcp.position, segment.waypoints[-1], atol=1e-9)
    assert reply.divergence.tcp_m < 0.005

    servo = fake.records("servoL")
    positions, orientations = world_path(servo)
    waypoints, quats = segment.waypoints, segment.orientations
    np.testing.assert_allclose(positions[0], waypoints[0], atol=1e-9)
    np.testing.assert_allclose(positions[-1], waypoints[-1], atol=1e-9)
    assert quat_angle(orientations[-1], quats[-1]) < 1e-7
    progress = []
    for p, q in zip(positions, orientations, strict=True):
        distance, i, f = project(p, waypoints)
        assert distance < 1e-9  # on the validated polyline
        assert quat_angle(q, slerp(quats[i], quats[i + 1], f)) < 1e-6  # with the validated SLERP orientation
        progress.append(i + f)
    assert np.all(np.diff(progress) >= -1e-9)  # forward through every waypoint, in order
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    assert steps.max() <= executor.config.max_tool_speed * DT * (1 + 1e-6)
    # 125 Hz: one target per 8 ms period, never faster (the fake's clock; the median, not every gap). How close to
    # the period the loop keeps is a real-time figure of the machine, not of the code: ag bench rtde measures it
    # (docs/results.md); a test sharing two cores with the slow tier's whole systems cannot hold it to 0.5 ms.
    intervals = np.diff([r["t"] for r in servo])
    assert float(np.median(intervals)) > 0.0075
    assert all(r["time"] == pytest.approx(DT) for r in servo)
    kinds = [r["kind"] for r in fake.records()]
    first_servo = kinds.index("servoL")
    assert "isPoseWithinSafetyLimits" in kinds[:first_servo]
    assert "servoStop" in kinds[first_servo:]
    assert fake.records("watchdog") == []  # the driver kept the controller's RTDE watchdog fed

    # A replay of the executed grant, and a validated segment that leaves the workspace box, are refused.
    with pytest.raises(RemoteError) as caught:
        await execute(client_bus, step)
    assert caught.value.code == "bad_token"
    high = await validated(client_bus, step.state, (0.0, 0.32, 0.0))
    with pytest.raises(RemoteError) as caught:
        await execute(client_bus, high)
    assert caught.value.code == "refused" and "workspace box" in caught.value.remote_message
    assert len(fake.records("servoL")) == len(servo)


async def test_a_protective_stop_mid_path_aborts_the_segment_and_recovery_needs_a_person(
    fake, rtde, start_service, client_bus, scene
):
    await start_service(TwinService, "main")
    await start_service(ExecutorService, "main", rtde())
    first = await reset(client_bus)
    await begin(client_bus, first)
    step = await validated(client_bus, first.state, (0.08, 0.0, -0.04))
    fake.call("protective_stop_after", servo_targets=12)
    reply = await execute(client_bus, step)
    assert not reply.ok
    assert "protective stop" in reply.reason and "segment aborted after" in reply.reason
    assert len(fake.records("servoL")) == 12  # nothing was executed after the stop
    # The episode is halted; the next grant is refused without touching the robot.
    after = await validated(client_bus, step.state, (0.02, 0.0, 0.0))
    with pytest.raises(RemoteError) as caught:
        await execute(client_bus, after)
    assert caught.value.code == "unsafe" and "halted" in caught.value.remote_message
    # A new episode cannot begin while the robot is protective-stopped, and the executor never unlocks it.
    second = await reset(client_bus, "ep2")
    with pytest.raises(RemoteError) as caught:
        await begin(client_bus, second)
    assert "protective-stopped" in caught.value.remote_message
    assert fake.state()["safety_mode"] == fake_ur.PROTECTIVE_STOP
    assert not [r for r in fake.records("dashboard") if "unlock" in r["command"]]

    # A person inspects the cell, unlocks the stop, and jogs the arm back to the start pose. Not a readiness wait:
    # the fake (like a UR) refuses an unlock within unlock_delay_s (0.3 s here) of the stop.
    await asyncio.sleep(0.3)
    assert fake.dashboard("unlock protective stop") == "Protective stop releasing"
    fake.call("set", joints=scene.robot_joints)
    programs = len(fake.records("program"))
    third = await reset(client_bus, "ep3")
    await begin(client_bus, third)
    assert len(fake.records("program")) == programs + 1  # ur_rtde's control script uploaded again
    again = await validated(client_bus, third.state, (0.05, 0.0, -0.03), episode="ep3")
    reply = await execute(client_bus, again)
    assert reply.ok, reply.reason


@pytest.mark.parametrize("trigger", ["abort", "liveliness"])
async def test_an_abort_stops_the_robot_mid_segment_with_stopl(
    fake, rtde, start_service, client_bus, peer: Callable[[], ZenohSettings], trigger
):
    await start_service(TwinService, "main")
    executor = await start_service(ExecutorService, "main", rtde("executor.max_tool_speed=0.04"))
    controller = await Bus.connect(peer(), "c0")
    try:
        controller.declare_alive("control", "main")  # plays the control service the episode depends on
        await eventually(  # the executor's session holds the token: its watch has seen it (begin records it)
            lambda: executor.bus.alive("control", timeout=0.5),
            "the executor sees control/main",
            until=lambda alive: ("control", "main") in alive,
        )
        first = await reset(client_bus)
        await begin(client_bus, first)
        step = await validated(client_bus, first.state, (0.08, 0.0, 0.0))
        running = asyncio.create_task(execute(client_bus, step))
        await wait_for_servo(fake, 15, running)
        asked = time.monotonic()  # the same clock as the fake's (CLOCK_MONOTONIC is system-wide)
        if trigger == "abort":
            stopped = await client_bus.request(
                keys.EXEC_ABORT.key("c0", "main"),
                keys.EXEC_ABORT,
                AbortRequest(episode_id="ep1", reason="operator"),
                TIMEOUT,
            )
            assert stopped.stopped
        else:
            await controller.close()  # control vanishes: its liveliness token goes with its session
        reply = await running
    finally:
        await controller.close()
    assert not reply.ok and "abort requested" in reply.reason, reply.reason
    assert ("aborted: operator" if trigger == "abort" else "control/main disappeared") in executor.halted
    records = fake.records()
    kinds = [r["kind"] for r in records]
    last_servo = len(kinds) - 1 - kinds[::-1].index("servoL")
    assert kinds[last_servo:].count("servoStop") == 1 and kinds[last_servo:].count("stopL") == 1
    total = int(reply.reason.split("aborted after ")[1].split("/")[1].split(" ")[0])
    assert len(fake.records("servoL")) < total
    # "At once": the last target reaches the robot soon after the stop was asked for (loose: 2 shared cores).
    last = fake.state()["boot"] + records[last_servo]["t"]
    assert last - asked < 0.5


async def test_a_dropped_connection_is_reconnected_between_segments_and_aborts_a_running_one(
    fake, rtde, start_service, client_bus, scene
):
    await start_service(TwinService, "main")
    executor = await start_service(ExecutorService, "main", rtde("executor.max_tool_speed=0.05"))
    first = await reset(client_bus)
    await begin(client_bus, first)
    assert executor.backend.connections == 1
    # Mid-episode the gripper may hold what the episode grasped: a reconnect must not mistake that for a
    # closed gripper at an episode's start.
    fake.call("set", gripper_object_at=150)
    holding = RobotiqGripper(fake.host, fake_ur.GRIPPER_PORT, speed=1.0)
    assert holding.close(lambda: None).holding
    holding.disconnect()
    fake.call("drop_connections")  # between segments
    await eventually(  # the driver noticed the loss (idle, it watches the connection): the next request reconnects
        lambda: health(client_bus, "executor"),
        "the executor noticing the dropped connection",
        until=lambda h: h.detail["rtde_connected"] is False,
    )
    step = await validated(client_bus, first.state, (0.03, 0.0, -0.02))
    reply = await execute(client_bus, step)
    assert reply.ok, reply.reason
    assert executor.backend.connections == 2

    nxt = await validated(client_bus, step.state, (0.06, 0.0, 0.0))
    running = asyncio.create_task(execute(client_bus, nxt))
    await wait_for_servo(fake, len(fake.records("servoL")) + 10, running)
    fake.call("drop_connections")  # during a segment
    reply = await running
    assert not reply.ok and "connection" in reply.reason, reply.reason
    # The robot stops on its own (the RTDE watchdog), a person brings it back; the next episode reconnects.
    fake.wait_for(lambda s: s["runtime_state"] != fake_ur.PLAYING, timeout=5)
    fake.call("set", joints=scene.robot_joints, gripper_object_at=None)
    opening = RobotiqGripper(fake.host, fake_ur.GRIPPER_PORT, speed=1.0)
    opening.open(lambda: None)
    opening.disconnect()
    second = await reset(client_bus, "ep2")
    await begin(client_bus, second)
    assert executor.backend.connections == 3
    detail = (await health(client_bus, "executor")).detail
    assert detail["rtde_connected"] and detail["rtde_connections"] == 3


async def test_an_emergency_stop_blocks_episodes_until_released_powered_and_brakes_released(
    fake, rtde, start_service, client_bus
):
    await start_service(TwinService, "main")
    await start_service(ExecutorService, "main", rtde())
    fake.call("emergency_stop")
    with pytest.raises(RemoteError) as caught:
        await begin(client_bus, await reset(client_bus))
    assert "emergency-stopped" in caught.value.remote_message
    fake.call("release_emergency_stop")
    with pytest.raises(RemoteError) as caught:
        await begin(client_bus, await reset(client_bus, "ep2"))
    assert "POWER_OFF" in caught.value.remote_message
    assert fake.dashboard("power on") == "Powering on"
    assert fake.dashboard("brake release") == "Brake releasing"
    third = await reset(client_bus, "ep3")
    await begin(client_bus, third)
    reply = await execute(
        client_bus, await validated(client_bus, third.state, (0.03, 0.0, 0.0), episode="ep3")
    )
    assert reply.ok, reply.reason


@pytest.mark.parametrize("gap", ["tcp", "grasp"])
async def test_the_divergence_monitor_reads_the_robot_and_halts_the_episode(
    fake, rtde, start_service, client_bus, gap
):
    await start_service(TwinService, "main")
    await start_service(ExecutorService, "main", rtde("executor.divergence_tcp=0.002"))
    first = await reset(client_bus)
    await begin(client_bus, first)
    if gap == "tcp":
        fake.call(
            "set", reported_error=[0.0025, 0, 0, 0, 0, 0]
        )  # a calibration gap: the robot is not where commanded
        step = await validated(client_bus, first.state, (0.03, 0.0, -0.02))
    else:
        fake.call("set", gripper_object_at=160)  # something between the fingers the twin does not know about
        step = await validated(client_bus, first.state, (0.03, 0.0, -0.02), gripper="close")
        assert step.grasped is None
    reply = await execute(client_bus, step)
    assert not reply.ok and "divergence from the twin" in reply.reason
    if gap == "tcp":
        assert reply.divergence.tcp_m == pytest.approx(0.0025, abs=1e-4)
    else:
        assert "does not expect" in reply.reason
    with pytest.raises(RemoteError) as caught:
        await execute(client_bus, await validated(client_bus, step.state, (0.01, 0.0, 0.0)))
    assert "halted" in caught.value.remote_message


def test_the_robotiq_driver_speaks_the_urcap_protocol(fake):
    polls = []
    gripper = RobotiqGripper(fake.host, fake_ur.GRIPPER_PORT, speed=1.0, force=0.5, timeout_s=5.0)
    try:
        gripper.activate(lambda: polls.append(1))
        assert gripper.get("STA") == 3
        fake.call("set", gripper_object_at=180)
        closed = gripper.close(lambda: polls.append(1))
        assert closed.holding and closed.position == 180
        opened = gripper.open(lambda: polls.append(1))
        assert not opened.holding and opened.position == 0
        fake.call("set", gripper_object_at=None)
        empty = gripper.close(lambda: polls.append(1))
        assert (
            not empty.holding and empty.position == 255 and empty.detail == "reached the requested position"
        )
        assert polls  # the caller's poll runs while the fingers travel (the watchdog is fed there)
        with pytest.raises(SafetyError, match="refused"):
            gripper.set(XYZ=1)
    finally:
        gripper.disconnect()
    commands = [r["command"] for r in fake.records("gripper")]
    assert commands[:2] == ["SET ACT 0", "SET ACT 1"] and "SET POS 255 SPE 255 FOR 128 GTO 1" in commands


@pytest.mark.slow
async def test_a_closed_gripper_blocks_the_episode_and_the_home_tool_opens_it(
    fake, rtde, start_service, client_bus
):
    """A jaw left closed blocks the next episode's begin (the executor opens nothing by itself); ``ag home`` opens
    it and the episode begins. Slow: ``ag home`` as its own process (CLI end to end) after the executor lets go of
    the robot (``release_after_s``)."""
    closing = RobotiqGripper(fake.host, fake_ur.GRIPPER_PORT, speed=1.0)
    closing.activate(lambda: None)
    closing.close(lambda: None)  # left closed by an earlier episode
    closing.disconnect()
    await start_service(TwinService, "main")
    await start_service(ExecutorService, "main", rtde("executor.rtde.release_after_s=1"))
    with pytest.raises(RemoteError) as caught:
        await begin(client_bus, await reset(client_bus))
    assert "gripper is closed" in caught.value.remote_message
    assert fake.state()["gripper_position"] == 255  # the executor opened nothing
    # The executor lets go of the idle robot after release_after_s: then the tool can take the RTDE inputs.
    await eventually(
        lambda: asyncio.to_thread(fake.state),
        "the executor releasing the robot's RTDE inputs",
        until=lambda state: state["rtde_inputs_owned"] == 0,
    )
    home = await asyncio.to_thread(
        subprocess.run,
        [sys.executable, "-m", "services.cli", "home", "--set", f'executor.rtde.host="{fake.host}"']
        + ["--task", "sponge_stacking", "--seed", str(SEED), "--yes"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert home.returncode == 0, home.stderr
    assert fake.state()["gripper_position"] == 0
    await begin(client_bus, await reset(client_bus, "ep2"))


@pytest.mark.slow
def test_the_home_tool_moves_the_arm_to_a_scene_start_only_when_told_to(fake):
    """``ag home`` without ``--yes`` only prints the move; with it, one moveJ to the scene's start. Slow: ``ag
    home`` twice as its own process (CLI end to end)."""
    target = tasks.load_task("sponge_stacking").reset(SEED + 1).robot_joints  # another seed: another start
    command = [
        sys.executable,
        "-m",
        "services.cli",
        "home",
        "--set",
        f'executor.rtde.host="{fake.host}"',
        "--task",
        "sponge_stacking",
        "--seed",
        str(SEED + 1),
    ]
    dry = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert dry.returncode == 2 and "--yes" in dry.stderr
    assert fake.records("moveJ") == []
    moved = subprocess.run([*command, "--yes"], capture_output=True, text=True, timeout=60)
    assert moved.returncode == 0, moved.stderr
    (move,) = fake.records("moveJ")
    np.testing.assert_allclose(move["q"], target, atol=1e-12)
    assert move["v"] == pytest.approx(0.3)
    np.testing.assert_allclose(fake.state()["q"], target, atol=1e-9)


@pytest.mark.slow
def test_ag_fake_ur_stands_in_for_the_robot_of_the_home_tool_until_interrupted(tmp_path: Path):
    """``ag fake-ur`` as a user runs it (the installed console script, outside the checkout): it starts the arm at
    the scene's start named, ``ag home`` moves it to another seed's start through the real ur_rtde library, and
    Ctrl+C ends it with exit 0. Slow: two console commands end to end."""
    ag = str(Path(sys.executable).with_name("ag"))
    for _ in range(10):  # an address of its own (another test's fake may hold one)
        host = f"127.{os.getpid() % 250 + 1}.{int.from_bytes(os.urandom(1), 'little') % 250 + 1}.3"
        process = subprocess.Popen(
            [ag, "fake-ur", "--host", host, "--task", "sponge_stacking", "--seed", "0"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=tmp_path,
        )
        assert process.stdout is not None
        if process.stdout.readline().startswith("ready"):
            break
        process.wait(timeout=10)
    else:
        raise AssertionError("no free loopback address for ag fake-ur")
    handle = FakeUR(process, host)
    try:
        start = tasks.load_task("sponge_stacking").reset(0).robot_joints
        np.testing.assert_allclose(handle.state()["q"], start, atol=1e-12)
        home = [ag, "home", "--task", "sponge_stacking", "--seed", "1", "--yes", "--set"]
        moved = subprocess.run(
            [*home, f'executor.rtde.host="{host}"'], capture_output=True, text=True, timeout=60, cwd=tmp_path
        )
        assert moved.returncode == 0, moved.stderr
        target = tasks.load_task("sponge_stacking").reset(1).robot_joints
        np.testing.assert_allclose(handle.state()["q"], target, atol=1e-9)
        assert [r["kind"] for r in handle.records() if r["kind"] == "moveJ"] == ["moveJ"]
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=10) == 0, process.stderr.read() if process.stderr else ""
    finally:
        handle.close()
        if process.stderr is not None:
            process.stderr.close()


async def test_the_robot_is_released_when_idle_and_taken_again_for_the_next_segment(
    fake, rtde, start_service, client_bus
):
    await start_service(TwinService, "main")
    executor = await start_service(ExecutorService, "main", rtde("executor.rtde.release_after_s=0.5"))
    first = await reset(client_bus)
    await begin(client_bus, first)
    step = await validated(client_bus, first.state, (0.03, 0.0, -0.02))
    # Idle: the driver gives the robot back (stopL, stopScript, disconnect; ur_rtde's disconnects take ~1 s).
    await eventually(
        lambda: not executor.backend.driver.alive(), "the idle robot released", timeout=5.0, interval=0.02
    )
    assert not executor.backend.driver.alive()
    assert fake.state()["runtime_state"] != fake_ur.PLAYING
    reply = await execute(client_bus, step)  # connects and prepares again, then runs the segment
    assert reply.ok, reply.reason
    assert executor.backend.connections == 2
    assert len(fake.records("setTcp")) == 2 and len(fake.records("setWatchdog")) == 2


async def test_without_a_reachable_controller_begin_fails_naming_the_host(
    tmp_path: Path, endpoint: str, secret: str, start_service, client_bus
):
    host = "127.254.254.254"  # nothing listens there
    project = make_config(
        tmp_path,
        endpoint,
        'executor.backends=["sim", "rtde"]',
        f'executor.rtde.host="{host}"',
        "executor.rtde.reconnect_attempts=2",
        "executor.rtde.reconnect_interval_s=0.1",
    )
    await start_service(TwinService, "main")
    await start_service(ExecutorService, "main", project)
    with pytest.raises(RemoteError) as caught:
        await begin(client_bus, await reset(client_bus))
    assert caught.value.code == "unsafe"
    assert f"cannot connect to the robot at {host} (2 attempts)" in caught.value.remote_message
    # The sim backend is still there for the next episode.
    started = await begin(client_bus, await reset(client_bus, "ep2"), backend="sim")
    assert started.backend == "sim"


async def test_a_stop_the_driver_does_not_act_on_faults_the_executor_until_a_person_resets_it(
    fake, rtde, start_service, client_bus
):
    """A frozen driver (SIGSTOP: it reads nothing, commands nothing) cannot carry out a stop. The executor notices
    the segment still running after ``stop_timeout_s``, kills the driver, answers the abort with the fault and refuses
    every episode until it is reset; the controller's RTDE watchdog is what stopped the arm."""
    await start_service(TwinService, "main")
    executor = await start_service(
        ExecutorService, "main", rtde("executor.max_tool_speed=0.04", "executor.stop_timeout_s=1.0")
    )
    first = await reset(client_bus)
    await begin(client_bus, first)
    running = asyncio.create_task(
        execute(client_bus, await validated(client_bus, first.state, (0.08, 0.0, 0.0)))
    )
    await wait_for_servo(fake, 15, running)
    driver = executor.backend.driver.process
    os.kill(driver.pid, signal.SIGSTOP)
    try:
        stopped = await client_bus.request(
            keys.EXEC_ABORT.key("c0", "main"),
            keys.EXEC_ABORT,
            AbortRequest(episode_id="ep1", reason="operator"),
            TIMEOUT,
        )
    finally:
        if driver.poll() is None:
            os.kill(driver.pid, signal.SIGCONT)
    assert not stopped.stopped and "still running 1 s after the stop" in stopped.faulted
    assert driver.wait(timeout=10) == -signal.SIGKILL  # the link to the robot was cut
    with pytest.raises(RemoteError):
        await running  # the segment ended with the driver
    assert fake.records("watchdog"), "the controller's watchdog stopped the program"
    assert (await health(client_bus, "executor")).detail["faulted"] == stopped.faulted
    second = await reset(client_bus, "ep2")
    with pytest.raises(RemoteError) as refused:
        await begin(client_bus, second)
    assert "faulted" in refused.value.remote_message and "reset" in refused.value.remote_message
    cleared = await client_bus.request(
        keys.EXEC_RESET.key("c0", "main"),
        keys.EXEC_RESET,
        ExecutorResetRequest(operator="test", note="arm inspected"),
        TIMEOUT,
    )
    assert cleared.cleared == stopped.faulted
    await begin(client_bus, await reset(client_bus, "ep3"))  # a fresh connection, episodes again


@pytest.mark.slow
def test_the_rtde_loop_benchmark_streams_a_path_and_reports_its_periods(tmp_path: Path):
    """``ag bench rtde`` end to end as the README runs it: the installed console script, from a directory outside the
    checkout, so nothing of the repository's ``tests/`` can be imported (briefly, unloaded: the figures themselves
    are the benchmark's, not a test's). Slow: a console command end to end, streaming a 2 s path in real time."""
    result = subprocess.run(
        [
            str(Path(sys.executable).with_name("ag")),
            "bench",
            "rtde",
            "--seconds",
            "2",
            "--load",
            "0",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    report = json.loads(result.stdout)
    assert report["completed"] == report["targets"] == 250 and report["aborted"] is None, result.stderr
    for key in (
        "period_p50_ms",
        "period_p99_ms",
        "period_max_ms",
        "late_cycles",
        "watchdog_trips",
        "scheduling",
    ):
        assert key in report
    # Servo targets go out at 125 Hz (8 ms): the median period shows the loop's rate, not twice or half of it.
    # A wide bound: this test runs on cores shared with the rest of the suite, where any cycle can be preempted;
    # the loop's timing itself (p99 <= 10 ms under load, on an otherwise idle machine) is `ag bench rtde`'s figure.
    assert 6.0 < report["period_p50_ms"] < 16.0, report
