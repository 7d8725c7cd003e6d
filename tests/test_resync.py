"""Re-registration from observed poses (issue 18), with real services on real Zenoh sessions.

The twin moves a body when a confident, self-consistent observation disagrees with it, bumps its version and the
executor, told by a ``resync`` grant, refuses every grant for the old version; a held body that slipped is corrected
in the gripper's frame; a correction past the safety bound halts instead. The ``sim`` perception source looks at the
executor's simulated world (the seam is the world's publication, no import); the test publishing frames itself on
``ag/<cell>/perception/<source>/poses`` is a perception source as any other peer.
"""

from __future__ import annotations

import asyncio
import math
import time
from pathlib import Path

import numpy as np
import pytest

from services.cli.reference import ReferenceSolver
from services.executor.service import ExecutorService
from services.perception.service import PerceptionService
from services.perception.simsource import SimSource
from services.twin.service import TwinService
from shared import keys
from shared.bus import Bus
from shared.errors import RemoteError
from shared.geometry import invert, matrix_pose, pose_matrix, quat_angle, quat_from_axis_angle
from shared.messages import (
    BeginRequest,
    CaptureRequest,
    ExecuteRequest,
    FilterRequest,
    ObservedPose,
    PerceptionFrame,
    Pose,
    Proposal,
    ResetRequest,
    ResyncRequest,
    RollbackRequest,
    SyncRequest,
    ValidateRequest,
    WorldState,
)
from shared.settings.twin import TwinConfig
from tests.conftest import (
    ended,
    episode_until,
    eventually,
    health,
    make_config,
    running_system,
    service_ready,
    twin_after,
)

TIMEOUT = 30.0
NOISY = ("executor.sim.position_noise=0.01", "executor.sim.yaw_noise_deg=5")


async def ask(bus: Bus, endpoint, request):
    return await bus.request(endpoint.key("c0", "main"), endpoint, request, TIMEOUT)


async def validated(bus: Bus, twin: TwinService, offset: tuple[float, float, float]):
    tcp = np.array(twin.twin.snapshot().tcp.position)
    filtered = await ask(
        bus,
        keys.TWIN_FILTER,
        FilterRequest(
            episode_id="ep1",
            version=twin.twin.version,
            stage=0,
            proposals=[Proposal(id=1, target=tuple(tcp + np.array(offset)))],
        ),
    )
    segment = filtered.outcomes[0].segment
    return await ask(
        bus, keys.TWIN_VALIDATE, ValidateRequest(episode_id="ep1", version=twin.twin.version, segment=segment)
    )


async def test_the_sim_source_re_registers_the_twin_and_the_old_grant_is_refused(
    start_service, client_bus, tmp_path: Path, endpoint: str
):
    project = make_config(tmp_path, endpoint, *NOISY)
    twin, executor, reset = await begun(start_service, client_bus, project)
    world = executor.backend.world

    def gap() -> float:  # the twin's worst body against the world's truth
        return max(
            float(np.linalg.norm(twin.twin.world.pose(n)[0] - world.pose(n)[0])) for n in world.movable()
        )

    before = gap()
    assert before > 0.01  # the world's reality gap (10 mm of noise per axis)
    # A segment the twin validated at this version, that the robot did not run (the twin goes back, as control does
    # when the executor refuses one): a grant for the old version.
    old = await validated(client_bus, twin, (0.0, 0.0, 0.04))
    assert old.ok
    await ask(
        client_bus,
        keys.TWIN_ROLLBACK,
        RollbackRequest(episode_id="ep1", from_version=old.state.version, to_version=reset.state.version),
    )
    # Only frames captured from now on count: the world is at rest since the begin, in the state it began in.
    reply = await ask(
        client_bus,
        keys.TWIN_RESYNC,
        ResyncRequest(
            episode_id="ep1", version=reset.state.version, after=time.time(), world_seq=executor.world_seq
        ),
    )
    assert reply.grant is not None and reply.corrections, reply.detail
    assert reply.state.version == reset.state.version + 1 == twin.twin.version
    assert {c.source for c in reply.corrections} == {"sim"}
    assert all(c.position_m > 0.005 or c.rotation_deg > 3 for c in reply.corrections)
    assert gap() < 0.006 < before  # now within the source's noise (1 mm) and the threshold (5 mm)
    synced = await ask(client_bus, keys.EXEC_SYNC, SyncRequest(grant=reply.grant, state=reply.state))
    assert synced.version == reply.state.version == executor.version
    with pytest.raises(RemoteError) as refused:
        await ask(client_bus, keys.EXEC_EXECUTE, ExecuteRequest(validated=old.validated, predicted=old.state))
    assert refused.value.code == "bad_token" and "stale" in refused.value.remote_message
    with pytest.raises(RemoteError) as replayed:  # the resync grant itself is used up
        await ask(client_bus, keys.EXEC_SYNC, SyncRequest(grant=reply.grant, state=reply.state))
    assert replayed.value.code == "bad_token"
    fresh = await validated(client_bus, twin, (0.0, 0.0, 0.04))  # planned from the re-registered state
    assert fresh.ok and fresh.validated.from_version == reply.state.version
    moved = await ask(
        client_bus, keys.EXEC_EXECUTE, ExecuteRequest(validated=fresh.validated, predicted=fresh.state)
    )
    assert moved.ok, moved.reason


async def test_a_capture_shows_the_world_state_the_executor_reached_and_never_one_before_it(
    start_service, client_bus, tmp_path: Path, endpoint: str
):
    """Re-registration asks the sim source for frames of the world state the executor's reply named (its
    ``world_seq``) instead of waiting for periodic captures: asked before the segment even ran, the answer waits for
    that state, shows it and nothing older (the seeded error of that state, stamped after the motion ended), and is
    the same however many periodic captures came before or between two asks."""
    project = make_config(tmp_path, endpoint, *NOISY)
    twin, executor, _ = await begun(start_service, client_bus, project)
    worlds: dict[int, WorldState] = {}

    async def on_world(_key: str, world: WorldState) -> None:
        worlds[world.seq] = world

    client_bus.subscribe(keys.EXEC_WORLD.key("c0", "main"), WorldState, on_world)
    await service_ready(client_bus, "executor", "main", token=False)  # the executor holds the subscriber now
    began = executor.world_seq
    assert began == 1  # counted per episode: the world this episode began in is its first state
    ahead = await validated(client_bus, twin, (0.0, 0.0, 0.04))
    capture = keys.PERCEPTION_CAPTURE.key("c0", "sim")
    window = project.twin.resync_frames

    def request(world_seq: int) -> CaptureRequest:
        return CaptureRequest(
            episode_id="ep1", after=time.time(), world_seq=world_seq, frames=window, wait_s=20
        )

    # The segment's end is state began + 2 (began + 1: the world moving); asked for before it exists.
    early = asyncio.get_running_loop().create_task(
        client_bus.request(capture, keys.PERCEPTION_CAPTURE, request(began + 2), TIMEOUT)
    )
    moved = await ask(
        client_bus, keys.EXEC_EXECUTE, ExecuteRequest(validated=ahead.validated, predicted=ahead.state)
    )
    assert moved.ok and moved.world_seq == began + 2 == executor.world_seq
    first = await early
    rest = await eventually(lambda: worlds.get(began + 2), "the world's state after the segment")
    assert worlds[began + 1].moving and not rest.moving
    assert first.source == "sim" and len(first.frames) == window and not first.idle
    assert all(
        f.episode_id == "ep1" and f.stamp >= rest.stamp for f in first.frames
    )  # never before the motion

    def poses(frames: list[PerceptionFrame]) -> list[list[tuple[str, tuple[float, ...]]]]:
        return [[(p.body, (*p.pose.position, *p.pose.orientation)) for p in f.poses] for f in frames]

    model = SimSource(project.perception[0])
    try:
        assert poses(first.frames) == poses(model.frames(rest, window, 0.0))  # exactly that state's frames
        # Another state of the same bodies has errors of its own: the frames name which state they show.
        assert poses(first.frames) != poses(model.frames(rest.model_copy(update={"seq": began}), window, 0.0))
    finally:
        model.close()
    published = (await health(client_bus, "perception", "sim")).detail["published"]
    await eventually(
        lambda: health(client_bus, "perception", "sim"),
        "more periodic captures",
        until=lambda h: h.detail["published"] >= published + 10,
    )
    again = await client_bus.request(capture, keys.PERCEPTION_CAPTURE, request(began + 2), TIMEOUT)
    assert poses(again.frames) == poses(first.frames)
    # Asked for the state the episode began in, the source shows the world as it is now: never an older one.
    older = await client_bus.request(capture, keys.PERCEPTION_CAPTURE, request(began), TIMEOUT)
    assert poses(older.frames) == poses(first.frames)
    assert twin.twin.version == ahead.state.version  # asking for frames changes nothing in the twin


async def test_a_sim_source_with_no_simulated_world_says_so_instead_of_being_waited_for(
    start_service, client_bus, tmp_path: Path, endpoint: str
):
    """On a dry run (or a robot) the executor publishes no world and names none (``world_seq`` None): asked for
    frames, the sim source answers that it sees nothing (``idle``), not after the wait it was granted."""
    project = make_config(tmp_path, endpoint)
    await start_service(TwinService, "main", project)
    await start_service(ExecutorService, "main", project)
    await start_service(PerceptionService, "sim", project)
    reset = await ask(
        client_bus, keys.TWIN_RESET, ResetRequest(episode_id="dry", task="sponge_stacking", seed=0)
    )
    begin = await ask(
        client_bus, keys.EXEC_BEGIN, BeginRequest(grant=reset.grant, scene=reset.scene, backend="dry-run")
    )
    assert begin.world_seq is None
    request = CaptureRequest(episode_id="dry", after=time.time(), world_seq=None, frames=5, wait_s=30)
    reply = await client_bus.request(
        keys.PERCEPTION_CAPTURE.key("c0", "sim"), keys.PERCEPTION_CAPTURE, request, TIMEOUT
    )
    assert reply.idle and not reply.frames, reply
    synced = await ask(
        client_bus,
        keys.TWIN_RESYNC,
        ResyncRequest(episode_id="dry", version=reset.state.version, after=time.time(), world_seq=None),
    )
    assert synced.grant is None and not synced.corrections and synced.frames == 0, synced


async def begun(start_service, client_bus: Bus, project):
    """Twin, executor and the sim perception source up, a sponge_stacking episode reset and begun on the sim world."""
    twin = await start_service(TwinService, "main", project)
    executor = await start_service(ExecutorService, "main", project)
    await start_service(PerceptionService, "sim", project)
    reset = await ask(
        client_bus, keys.TWIN_RESET, ResetRequest(episode_id="ep1", task="sponge_stacking", seed=0)
    )
    await ask(client_bus, keys.EXEC_BEGIN, BeginRequest(grant=reset.grant, scene=reset.scene, backend="sim"))
    return twin, executor, reset


def frames(source: str, body: str, pose: np.ndarray, count: int = 3, confidence: float = 0.9):
    position, orientation = matrix_pose(pose)
    now = time.time()
    observed = ObservedPose(
        body=body, pose=Pose(position=tuple(position), orientation=tuple(orientation)), confidence=confidence
    )
    return {
        source: [
            PerceptionFrame(
                source=source, seq=k, stamp=now + 0.01 * k, episode_id="ep", poses=[observed.model_copy()]
            )
            for k in range(count)
        ]
    }


def test_a_held_object_that_slipped_is_corrected_in_the_gripper_frame():
    twin = twin_after("sponge_stacking", 0, 1)  # the yellow sponge is held
    try:
        held = twin.world.attached
        assert held == "yellow_sponge"
        tcp = twin.world.tcp_matrix()
        # It slipped 15 mm along the jaw's closing direction and turned 8 degrees about the tool axis.
        slipped = twin.world.grasp_in_tcp @ pose_matrix(
            (0.0, 0.015, 0.0), quat_from_axis_angle((0, 0, 1), 0.14)
        )
        seen = tcp @ slipped
        request = ResyncRequest(episode_id="ep", version=twin.version, after=0.0)
        reply = twin.resync(request, frames("cam", held, seen))
        (correction,) = reply.corrections
        assert correction.held and correction.body == held and 0.012 < correction.position_m < 0.018
        assert reply.state.grasp is not None
        grasp = pose_matrix(reply.state.grasp.position, reply.state.grasp.orientation)
        assert np.linalg.norm(grasp[:3, 3] - slipped[:3, 3]) < 0.002
        assert math.degrees(quat_angle(matrix_pose(grasp)[1], matrix_pose(slipped)[1])) < 1.0
        # Carried on, it rides where the hand really holds it (the constraint holds the new grasp).
        start = np.array(reply.state.tcp.position)
        segment = twin.interpolate(
            Proposal(id=1, target=tuple(start + [0.0, 0.0, 0.05])),
            start,
            np.array(reply.state.tcp.orientation),
            None,
        )
        lifted = twin.validate(ValidateRequest(episode_id="ep", version=twin.version, segment=segment))
        assert lifted.ok, lifted.reason
        relative = invert(twin.world.tcp_matrix()) @ pose_matrix(*twin.world.pose(held))
        assert np.linalg.norm(relative[:3, 3] - slipped[:3, 3]) < 0.003
    finally:
        twin.close()


@pytest.mark.parametrize(
    ("offset", "expected"),
    [
        pytest.param((0.2, 0.0, 0.0), "safety bound", id="past-the-safety-bound-halts"),
        pytest.param((0.003, 0.0, 0.0), "", id="within-the-threshold-moves-nothing"),
    ],
)
def test_a_correction_past_the_safety_bound_halts_and_a_small_one_is_left(offset, expected):
    twin = twin_after("sponge_stacking", 0, 0)
    try:
        version = twin.version
        pose = pose_matrix(*twin.world.pose("blue_sponge"))
        pose[:3, 3] += offset
        request = ResyncRequest(episode_id="ep", version=version, after=0.0)
        reply = twin.resync(request, frames("cam", "blue_sponge", pose))
        assert expected in reply.halt and bool(reply.halt) == bool(expected)
        assert reply.grant is None and not reply.corrections and twin.version == version
        assert np.allclose(twin.world.pose("blue_sponge")[0], pose[:3, 3] - np.array(offset), atol=1e-6)
    finally:
        twin.close()


def test_observations_that_disagree_or_are_unsure_are_not_used():
    twin = twin_after("sponge_stacking", 0, 0)
    try:
        pose = pose_matrix(*twin.world.pose("blue_sponge"))
        pose[:3, 3] += (0.03, 0.0, 0.0)
        jumpy = frames("cam", "blue_sponge", pose)
        jump = Pose(position=tuple(pose[:3, 3] + (0.0, 0.02, 0.0)), orientation=matrix_pose(pose)[1])
        jumpy["cam"][1].poses = [jumpy["cam"][1].poses[0].model_copy(update={"pose": jump})]
        request = ResyncRequest(episode_id="ep", version=twin.version, after=0.0)
        reply = twin.resync(request, jumpy)
        assert not reply.corrections and "apart" in reply.detail
        unsure = twin.resync(request, frames("cam", "blue_sponge", pose, confidence=0.2))
        assert not unsure.corrections
        few = twin.resync(request, frames("cam", "blue_sponge", pose, count=TwinConfig().resync_window - 1))
        assert not few.corrections
        sure = twin.resync(request, frames("cam", "blue_sponge", pose))
        assert [c.body for c in sure.corrections] == ["blue_sponge"]
    finally:
        twin.close()


async def test_frames_from_any_perception_peer_reach_the_twin_and_bad_ones_are_dropped(
    start_service, client_bus, tmp_path: Path, endpoint: str
):
    """A frame published by any peer on a perception key reaches the twin; garbage and a NaN pose are dropped (the
    twin goes on answering), never written into its world."""
    twin = await start_service(TwinService, "main", make_config(tmp_path, endpoint))
    key = keys.PERCEPTION_POSES.key("c0", "cam")
    client_bus.session.put(key, b"\x93not msgpack")
    nan = ObservedPose.model_construct(
        body="blue_sponge", pose=Pose(position=(math.nan, 0.0, 0.7)), confidence=1.0
    )
    client_bus.publish_raw(
        key,
        PerceptionFrame.model_construct(source="bad", seq=1, stamp=time.time(), episode_id="", poses=[nan]),
    )
    client_bus.publish(key, keys.PERCEPTION_POSES, PerceptionFrame(source="cam", seq=2, stamp=time.time()))
    await eventually(lambda: twin.observations.sources(), "the twin hearing the cam source")
    assert twin.observations.sources() == ["cam"]  # the NaN frame never got in
    with pytest.raises(ValueError, match="finite"):
        ObservedPose(body="b", pose=Pose(position=(math.nan, 0.0, 0.0)), confidence=1.0)


def test_a_round_body_turned_about_its_axis_is_neither_corrected_nor_a_fault():
    """A round bowl looks the same at every yaw: 50 degrees about its axis is no disagreement (past the 45 degree
    bound it would otherwise halt); moved as well, it is corrected by the move alone. (A tape roll is not round
    here: the jaw closes along its x axis, a 180 degree symmetry.)"""
    twin = twin_after("water_pouring", 0, 0)
    try:
        pose = pose_matrix(*twin.world.pose("steel_bowl")) @ pose_matrix(
            (0, 0, 0), quat_from_axis_angle((0, 0, 1), 0.87)
        )
        request = ResyncRequest(episode_id="ep", version=twin.version, after=0.0)
        turned = twin.resync(request, frames("cam", "steel_bowl", pose))
        assert not turned.halt and not turned.corrections, turned
        pose[:3, 3] += (0.02, 0.0, 0.0)
        moved = twin.resync(request, frames("cam", "steel_bowl", pose))
        (correction,) = moved.corrections
        assert 0.018 < correction.position_m < 0.022 and correction.rotation_deg < 0.5
    finally:
        twin.close()


async def test_a_source_that_sees_nothing_is_not_waited_for(
    start_service, client_bus, tmp_path: Path, endpoint: str
):
    """A sim source on a dry run sees no world: its empty frames end the twin's wait at once, not after
    ``resync_wait_s`` (here 5 s) at every step."""
    await start_service(TwinService, "main", make_config(tmp_path, endpoint, "twin.resync_wait_s=5"))
    reset = await ask(
        client_bus, keys.TWIN_RESET, ResetRequest(episode_id="ep1", task="sponge_stacking", seed=0)
    )
    key = keys.PERCEPTION_POSES.key("c0", "sim")
    client_bus.publish(key, keys.PERCEPTION_POSES, PerceptionFrame(source="sim", seq=0, stamp=time.time()))
    after = time.time()

    async def empty_frames() -> None:
        for seq in range(1, 200):
            client_bus.publish(
                key, keys.PERCEPTION_POSES, PerceptionFrame(source="sim", seq=seq, stamp=time.time())
            )
            await asyncio.sleep(0.03)

    publisher = asyncio.get_running_loop().create_task(empty_frames())
    try:
        reply = await ask(
            client_bus,
            keys.TWIN_RESYNC,
            ResyncRequest(episode_id="ep1", version=reset.state.version, after=after),
        )
    finally:
        publisher.cancel()
    assert reply.grant is None and not reply.corrections and reply.waited_ms < 2000, reply


@pytest.mark.slow
async def test_an_episode_whose_world_is_off_past_the_safety_bound_halts_before_it_moves(tmp_path: Path):
    """The whole system under ``ag up``'s supervisor (the sim perception source included): with a safety bound of
    5 mm and 10 mm of reset noise in the world, the first re-registration refuses, the episode fails saying so, and
    the robot never moved.

    Slow: every service as its own process under ag up's supervisor, an episode through them."""
    bound = ("twin.resync_max_correction=0.005", *NOISY, "planner.max_steps=5")
    async with running_system(tmp_path, *bound) as (supervisor, client, _):
        response = await client.post("/episodes", json={"task": "sponge_stacking", "seed": 0})
        assert response.status_code == 201, response.text
        record = await episode_until(client, response.json()["id"], ended, timeout=90)
        assert record["status"] == "failed" and "safety bound" in record["reason"], record["reason"]
        assert record["steps"] == 0
        executor = await health(supervisor.require_hub(), "executor")
        assert executor.detail["executed"] == 0


def test_a_missed_grasp_lets_go_of_the_body_where_it_is_seen_or_halts_unseen():
    """The gripper closed on nothing where the twin believed it holds the sponge: the twin lets go, keeps the jaw
    closed (as the robot's is) and places the sponge where it is seen, however close that is to its belief; with
    nothing seeing it the twin cannot tell where it is and the episode halts."""
    twin = twin_after("sponge_stacking", 0, 1)  # the yellow sponge is held
    try:
        held = twin.world.attached
        assert held == "yellow_sponge"
        version = twin.version
        unseen = twin.resync(
            ResyncRequest(episode_id="ep", version=version, after=0.0, gripper_empty=True), {}
        )
        assert "missed" in unseen.halt and "not seen" in unseen.halt and unseen.grant is None
        assert twin.world.attached == held and twin.version == version  # nothing changed
        # Seen 2 mm from the twin's belief: below resync_position, moved all the same (it is no longer held).
        seen = pose_matrix(*twin.world.pose(held))
        seen[:3, 3] += (0.002, 0.0, 0.0)
        request = ResyncRequest(episode_id="ep", version=version, after=0.0, gripper_empty=True)
        reply = twin.resync(request, frames("cam", held, seen))
        assert not reply.halt and reply.grant is not None and reply.state.version == version + 1
        (correction,) = reply.corrections
        assert correction.body == held and not correction.held
        assert reply.state.attached is None and reply.state.grasp is None and reply.state.gripper_closed
    finally:
        twin.close()


@pytest.mark.parametrize("policy", ["retry", "halt"])
async def test_a_grasp_that_closes_on_nothing_is_retried_not_a_fault(
    policy: str, start_service, client_bus, tmp_path: Path, endpoint: str
):
    """The twin validates a grasp of the yellow sponge, which in the world lies 8 cm away (pushed, say): the jaw
    closes on nothing. With ``[executor] missed_grasp = "retry"`` the executor answers so without halting; the twin,
    told the gripper is empty, lets go and re-registers the sponge where the sim source sees it, and the executor
    takes the next grant. With ``"halt"`` the episode stops as on any divergence."""
    project = make_config(tmp_path, endpoint, f'executor.missed_grasp="{policy}"')
    twin, executor, _ = await begun(start_service, client_bus, project)
    world = executor.backend.world
    position, orientation = world.pose("yellow_sponge")
    world.set_pose("yellow_sponge", position + np.array([0.0, 0.08, 0.0]), orientation)
    solver = ReferenceSolver(twin.twin)
    solver._grasp(0, twin.twin.task.stages[0])  # validated segment by segment in the twin, as it believes
    for grant in solver.replies:
        reply = await ask(
            client_bus, keys.EXEC_EXECUTE, ExecuteRequest(validated=grant.validated, predicted=grant.state)
        )
    assert not reply.ok and "closed on nothing" in reply.reason
    assert reply.missed_grasp == (policy == "retry")
    assert bool(executor.halted) == (policy == "halt")
    if policy == "halt":
        return
    assert executor.version == twin.twin.version  # the robot is where the twin predicted
    synced = await ask(
        client_bus,
        keys.TWIN_RESYNC,
        ResyncRequest(
            episode_id="ep1",
            version=twin.twin.version,
            after=time.time(),
            world_seq=reply.world_seq,
            gripper_empty=True,
        ),
    )
    assert not synced.halt and synced.grant is not None, synced
    assert synced.state.attached is None and synced.state.gripper_closed
    seen = np.array(next(b.position for b in synced.state.bodies if b.name == "yellow_sponge"))
    assert np.linalg.norm(seen - world.pose("yellow_sponge")[0]) < 0.005  # where the world has it
    moved_on = await ask(client_bus, keys.EXEC_SYNC, SyncRequest(grant=synced.grant, state=synced.state))
    assert moved_on.version == synced.state.version == executor.version
    up = await validated(client_bus, twin, (0.0, 0.0, 0.03))  # the episode goes on from there
    assert up.ok, up.reason
    lifted = await ask(
        client_bus, keys.EXEC_EXECUTE, ExecuteRequest(validated=up.validated, predicted=up.state)
    )
    assert lifted.ok, lifted.reason
