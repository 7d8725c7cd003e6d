"""VLA policies over their authors' protocols (issue 17): the wire formats byte for byte against frames made by the
protocols' own encoders, the clients against local servers that speak each protocol as the public servers do, the
mapping of actions to TCP targets, and whole policy episodes through the real twin, render and executor services:
a policy's action moves the robot only as a filtered, validated, granted segment, and what the filter refuses, or a
chunk with NaN, or no answer in time, is a failed step with its reason.
"""

from __future__ import annotations

import asyncio
import json
import math
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from services.cli import report
from services.cli.policy_server import OpenPIProtocolServer, OpenVLAProtocolServer, ScriptedPolicy
from services.control.policy_clients import (
    dumps_json_numpy,
    loads_json_numpy,
    pack_msgpack,
    policy_client,
    unpack_msgpack,
    validate_chunk,
)
from services.control.policy_loop import WORLD_BASE, action_target, state_vector
from services.control.records import EpisodeRecord, EpisodeRequest, StepRecord
from services.control.service import ControlService
from services.control.store import EpisodeStore
from services.executor.service import ExecutorService
from services.perception.service import PerceptionService
from services.render.service import RenderService
from services.twin.service import TwinService
from services.twin.twin import DigitalTwin
from shared.config import PROJECT_ROOT, read_toml, validate
from shared.errors import ConfigError, PolicyError
from shared.geometry import quat_angle, quat_from_axis_angle, quat_multiply
from shared.messages import FilterRequest, Pose, Proposal, TwinState
from shared.settings.control import PolicyConfig
from shared.settings.executor import WorkspaceBox
from shared.settings.project import ProjectConfig
from shared.settings.twin import TwinConfig
from shared.sim import cell

from .conftest import episode_in_process, make_config, subprocess_env

FRAMES = Path(__file__).parent / "data" / "policy_frames"
IMAGE = (np.arange(8 * 8 * 3) * 7 % 256).astype(np.uint8).reshape(8, 8, 3)
JOINTS = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], dtype=np.float32)


def spec(**fields: Any) -> PolicyConfig:
    base: dict[str, Any] = {
        "name": "p",
        "provider": "openpi",
        "host": "127.0.0.1",
        "port": 1,
        "action": "ee_delta",
    }
    return PolicyConfig.model_validate(base | fields)


# ------------------------------------------------------------------------------------------- the wire
def test_an_observation_packs_to_the_bytes_openpi_clients_msgpack_numpy_makes():
    observation = {
        "observation/exterior_image_1_left": IMAGE,
        "observation/joint_position": JOINTS,
        "observation/gripper_position": np.array([0.0], dtype=np.float32),
        "prompt": "stack the sponges",
    }
    assert pack_msgpack(observation) == (FRAMES / "openpi_observation.msgpack").read_bytes()
    back = unpack_msgpack((FRAMES / "openpi_observation.msgpack").read_bytes())
    np.testing.assert_array_equal(back["observation/exterior_image_1_left"], IMAGE)
    assert (
        back["observation/exterior_image_1_left"].dtype == np.uint8 and back["prompt"] == "stack the sponges"
    )


def test_openpi_metadata_and_action_frames_decode_with_their_dtypes():
    metadata = unpack_msgpack((FRAMES / "openpi_metadata.msgpack").read_bytes())
    assert metadata == {"action_horizon": 10, "robot": "ur5e", "scale": 0.5}
    assert type(metadata["scale"]) is np.float32  # a numpy scalar travels as __npgeneric__
    answer = unpack_msgpack((FRAMES / "openpi_actions.msgpack").read_bytes())
    expected = (np.arange(70, dtype=np.float32).reshape(10, 7) - 35) / 100
    np.testing.assert_array_equal(answer["actions"], expected)
    assert answer["actions"].dtype == np.float32 and answer["server_timing"] == {"infer_ms": 12.5}
    assert pack_msgpack(answer) == (FRAMES / "openpi_actions.msgpack").read_bytes()


def test_an_openvla_request_is_the_document_json_numpy_writes_and_its_answers_decode():
    request = {"image": IMAGE, "instruction": "stack the sponges", "unnorm_key": "bridge_orig"}
    assert dumps_json_numpy(request) == (FRAMES / "openvla_request.json").read_text()
    action = np.array([0.01, -0.02, 0.003, 0.0, 0.1, -0.1, 1.0], dtype=np.float32)
    np.testing.assert_array_equal(loads_json_numpy((FRAMES / "openvla_action.json").read_text()), action)
    chunk = loads_json_numpy((FRAMES / "openvla_oft_actions.json").read_text())
    np.testing.assert_array_equal(np.stack(chunk), np.stack([action, action * 2]))
    double = loads_json_numpy((FRAMES / "openvla_double_encoded.json").read_text())
    np.testing.assert_array_equal(loads_json_numpy(double), action)


@pytest.mark.parametrize(
    "frame",
    [
        pytest.param({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}, id="object"),
        pytest.param(
            {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "nonsense", b"shape": [1]}, id="dtype"
        ),
        pytest.param({b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f8", b"shape": [1]}, id="short"),
    ],
)
def test_a_frame_with_an_unsafe_or_broken_array_is_a_policy_error(frame):
    import msgpack

    with pytest.raises(PolicyError):
        unpack_msgpack(msgpack.packb({"actions": frame}))


@pytest.mark.parametrize(
    ("actions", "settings", "says"),
    [
        pytest.param(np.array([[0.0, np.nan, 0, 0, 0, 0, 0]]), {}, "holds nan at dimension 1", id="nan"),
        pytest.param(np.full((2, 7), np.inf), {}, "holds inf", id="inf"),
        pytest.param(np.zeros((2, 3, 7)), {}, "expected (H, D)", id="3d"),
        pytest.param(np.zeros((0, 7)), {}, "expected (H, D)", id="empty"),
        pytest.param(np.zeros((4, 8)), {"action_dim": 7}, "expected D = 7", id="width"),
        pytest.param(np.zeros((4, 6)), {"gripper_index": 6}, "needs D >= 7", id="no-gripper-dim"),
        pytest.param(np.array(["a", "b"]), {}, "not numbers", id="strings"),
        pytest.param({"x": 1}, {}, "not an array", id="dict"),
    ],
)
def test_unusable_chunks_are_refused_naming_what_is_wrong(actions, settings, says):
    with pytest.raises(PolicyError, match="policy p: ") as caught:
        validate_chunk(actions, spec(**settings))
    assert says in caught.value.message


def test_a_single_action_and_an_oft_list_become_chunks():
    assert validate_chunk(np.zeros(7, dtype=np.float32), spec()).shape == (1, 7)
    assert validate_chunk([np.zeros(7), np.ones(7)], spec()).shape == (2, 7)


# ------------------------------------------------------------------------------------------ the config
@pytest.mark.parametrize(
    ("fields", "says"),
    [
        pytest.param({"host": None, "port": None}, "set url, or host and port", id="nowhere"),
        pytest.param({"url": "http://x:1", "host": None}, "must start with ws:// or wss://", id="scheme"),
        pytest.param({"gripper_index": 2}, "overlaps the ee_delta dimensions 0..5", id="gripper-overlap"),
        pytest.param({"provider": "rt2"}, "provider", id="provider"),
        pytest.param({"name": "Pi 0"}, "name", id="name"),
    ],
)
def test_a_bad_policy_table_names_the_field(tmp_path, fields, says):
    table = {"name": "p", "provider": "openpi", "host": "127.0.0.1", "port": 1, "action": "ee_delta"} | fields
    inline = ", ".join(f"{k} = {json.dumps(v)}" for k, v in table.items() if v is not None)
    with pytest.raises(ConfigError) as caught:
        make_config(tmp_path, "tcp/127.0.0.1:1", f"policies=[{{{inline}}}]")
    assert "policies.0" in caught.value.message and says in caught.value.message


def test_policy_names_are_unique_and_variants_name_a_policy_or_a_method(tmp_path):
    table = '{name = "p", provider = "openpi", host = "h", port = 1, action = "ee_delta"}'
    with pytest.raises(ConfigError, match="policy names must be unique"):
        make_config(tmp_path, "tcp/127.0.0.1:1", f"policies=[{table}, {table}]")
    assert EpisodeRequest(task="sponge_stacking", variant="policy:pi05").variant == "policy:pi05"
    for bad in ("policy:", "policy:Pi 0", "pi05", "fulll"):
        with pytest.raises(ValueError, match="is not a variant"):
            EpisodeRequest(task="sponge_stacking", variant=bad)


# ------------------------------------------------------------------------------------ actions to targets
def _state(**update: Any) -> TwinState:
    joints = [-0.40435, -1.94133, 2.17040, -1.79986, -1.57080, -0.40435]
    position, orientation = cell_kin().tcp_pose(joints)
    base = {
        "episode_id": "ep",
        "scene_id": "s",
        "version": 1,
        "joints": joints,
        "tcp": Pose(position=tuple(position), orientation=tuple(orientation)),
        "gripper_closed": False,
        "bodies": [],
    }
    return TwinState.model_validate(base | update)


def cell_kin():
    from shared.sim import ur5e

    return ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)


def test_ee_deltas_are_in_the_robot_base_frame_and_turn_the_tool():
    state = _state()
    target = action_target(spec(rotation="rpy"), np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.1]), state)
    # The base's x axis is the world's -y (the robot faces the table from its near edge).
    np.testing.assert_allclose(target.position - np.array(state.tcp.position), [0.0, -0.01, 0.0], atol=1e-9)
    assert quat_angle(target.orientation, state.tcp.orientation) == pytest.approx(0.1, abs=1e-6)
    scaled = action_target(spec(rotation="none", translation_scale=0.05), np.array([0.0, 1.0, 0.0]), state)
    np.testing.assert_allclose(scaled.position - np.array(state.tcp.position), [0.05, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(scaled.orientation, state.tcp.orientation, atol=1e-12)
    vector = state_vector(["tcp", "gripper"], state)
    np.testing.assert_allclose(
        vector[:3], WORLD_BASE.T @ (np.array(state.tcp.position) - cell.ROBOT_BASE), atol=1e-6
    )
    assert vector[6] == 0.0 and vector.dtype == np.float32  # the jaw open


def test_joint_actions_become_the_pose_the_ur5e_reaches_there():
    state = _state()
    q = np.array(state.joints) + np.array([0.05, -0.03, 0.02, 0.0, 0.0, 0.1])
    expected_position, expected_orientation = cell_kin().tcp_pose(q)
    by_position = action_target(spec(action="joint_position"), q, state)
    np.testing.assert_allclose(by_position.position, expected_position, atol=1e-9)
    assert quat_angle(by_position.orientation, expected_orientation) < 1e-6
    velocity = (q - np.array(state.joints)) / 0.2
    by_velocity = action_target(spec(action="joint_velocity", control_dt_s=0.2), velocity, state)
    np.testing.assert_allclose(by_velocity.position, expected_position, atol=1e-9)


@pytest.mark.parametrize(
    ("value", "closed_when", "closed_now", "command"),
    [
        pytest.param(0.9, "above", False, "close", id="pi0-closes"),
        pytest.param(0.9, "above", True, "none", id="already-closed"),
        pytest.param(0.1, "above", True, "open", id="pi0-opens"),
        pytest.param(0.0, "below", False, "close", id="bridge-0-closes"),
        pytest.param(1.0, "below", True, "open", id="bridge-1-opens"),
    ],
)
def test_the_gripper_dimension_commands_only_a_change(value, closed_when, closed_now, command):
    policy = spec(gripper_index=6, gripper_closed_when=closed_when)
    action = np.array([0, 0, 0, 0, 0, 0, value], dtype=np.float64)
    assert action_target(policy, action, _state(gripper_closed=closed_now)).gripper == command


# ---------------------------------------------------------------------------------- clients and servers
class Scripted:
    """A test policy: answers from ``replies`` in order (an exception raises on the server, a float sleeps)."""

    def __init__(self, *replies: Any) -> None:
        self.replies = list(replies)
        self.seen: list[dict[str, Any]] = []

    async def __call__(self, observation: dict[str, Any]) -> Any:
        self.seen.append(observation)
        reply = self.replies.pop(0) if len(self.replies) > 1 else self.replies[0]
        if isinstance(reply, float):
            await asyncio.sleep(reply)
            return {"actions": np.zeros((2, 7))}
        if isinstance(reply, Exception):
            raise reply
        return reply


async def test_the_openpi_client_reads_metadata_sends_the_key_and_survives_a_server_error(monkeypatch):
    monkeypatch.setenv("TEST_OPENPI_KEY", "sk-test-0123456789")
    chunk = np.arange(14, dtype=np.float32).reshape(2, 7) / 100
    handler = Scripted({"actions": chunk}, RuntimeError("CUDA out of memory"), {"actions": chunk * 2})
    server = OpenPIProtocolServer(handler, metadata={"action_horizon": 2}, api_key="sk-test-0123456789")
    await server.start()
    client = policy_client(spec(url=server.url, host=None, port=None, api_key_env="TEST_OPENPI_KEY"))
    try:
        observation = {"observation/image": IMAGE, "prompt": "stack"}
        np.testing.assert_allclose(await client.infer(observation), chunk)
        assert client.metadata == {"action_horizon": 2}
        assert server.headers[-1]["authorization"] == "Api-Key sk-test-0123456789"
        np.testing.assert_array_equal(handler.seen[0]["observation/image"], IMAGE)
        with pytest.raises(PolicyError, match="server error: Traceback") as caught:
            await client.infer(observation)
        assert "CUDA out of memory" in caught.value.message
        np.testing.assert_allclose(await client.infer(observation), chunk * 2)  # a new connection
        assert len([h for h in server.headers if "authorization" in h]) == 2
    finally:
        await client.close()
        await server.stop()


async def test_an_openpi_server_without_the_key_or_that_is_silent_is_a_clear_error(monkeypatch):
    # Silent for 1.5 s, five times the client's deadline: a client that kept the connection would read this late
    # answer (zeros) as the next call's, and the server's stop waits for it.
    handler = Scripted(1.5, {"actions": np.ones((2, 7))})
    server = OpenPIProtocolServer(handler, api_key="sk-test-0123456789")
    await server.start()
    monkeypatch.setenv("WRONG_KEY", "sk-wrong-000000")
    wrong = policy_client(spec(url=server.url, host=None, port=None, api_key_env="WRONG_KEY"))
    with pytest.raises(PolicyError, match=r"cannot connect.*401"):
        await wrong.infer({"prompt": "x"})
    monkeypatch.setenv("RIGHT_KEY", "sk-test-0123456789")
    client = policy_client(spec(url=server.url, host=None, port=None, api_key_env="RIGHT_KEY", timeout_s=0.3))
    try:
        started = time.monotonic()
        with pytest.raises(PolicyError, match=r"no actions within 0\.3 s") as caught:
            await client.infer({"prompt": "x"})
        assert caught.value.code == "timeout" and time.monotonic() - started < 2.0
        # The late answer of the silent call is not taken for the next one's: a fresh connection answers.
        np.testing.assert_array_equal(await client.infer({"prompt": "y"}), np.ones((2, 7)))
    finally:
        await client.close()
        await server.stop()
    monkeypatch.delenv("RIGHT_KEY")
    with pytest.raises(ConfigError, match=r"policies\.p\.api_key_env: the environment variable RIGHT_KEY"):
        policy_client(spec(api_key_env="RIGHT_KEY"))


async def test_the_openvla_client_speaks_act_for_openvla_and_oft_answers():
    action = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], dtype=np.float32)
    handler = Scripted(
        action,  # OpenVLA: one action
        [action, action * 2, action * 3],  # OpenVLA-OFT: a list of actions
        dumps_json_numpy(action),  # the double-encoded form
        KeyError("full_image"),  # deploy.py answers the JSON string "error"
        np.array([np.nan] * 7),
    )
    server = OpenVLAProtocolServer(handler)
    await server.start()
    client = policy_client(
        spec(provider="openvla", url=server.url, host=None, port=None, unnorm_key="bridge_orig")
    )
    try:
        observation = {"image": IMAGE, "instruction": "stack the sponges"}
        np.testing.assert_allclose(await client.infer(observation), action[None])
        assert handler.seen[0]["unnorm_key"] == "bridge_orig"
        np.testing.assert_array_equal(handler.seen[0]["image"], IMAGE)
        assert (await client.infer(observation)).shape == (3, 7)
        np.testing.assert_allclose(await client.infer(observation), action[None])
        with pytest.raises(PolicyError, match="server error: it answered 'error'"):
            await client.infer(observation)
        with pytest.raises(PolicyError, match="action 0 of the chunk holds nan at dimension 0"):
            await client.infer(observation)
    finally:
        await client.close()
        await server.stop()


# ------------------------------------------------------------------------------------- whole episodes
async def _served(
    client_bus, project: ProjectConfig, tmp_path: Path, server: Any, variant: str
) -> tuple[EpisodeRecord, EpisodeRecord]:
    """One policy episode against ``server`` (stopped after it): the record returned and the one kept in the store."""
    try:
        with EpisodeStore(tmp_path / "policy.sqlite") as store:
            record = await episode_in_process(client_bus, project, store, variant)
            return record, store.require(record.id)
    finally:
        await server.stop()


def _toward_start(offset: tuple[float, float, float]) -> tuple[np.ndarray, tuple[float, float, float]]:
    """The base-frame TCP of sponge_stacking's reset pose, and a goal ``offset`` from it."""
    tcp = WORLD_BASE.T @ (np.array(_state().tcp.position) - cell.ROBOT_BASE)
    goal = tcp + np.array(offset)
    return tcp, (float(goal[0]), float(goal[1]), float(goal[2]))


def _with_policy(tmp_path: Path, endpoint: str, *extra: str, **table: Any) -> ProjectConfig:
    inline = ", ".join(f"{k} = {_toml(v)}" for k, v in table.items())
    return make_config(tmp_path, endpoint, f"policies=[{{{inline}}}]", *extra)


def _toml(value: Any) -> str:
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml(v)}" for k, v in value.items()) + "}"
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return json.dumps(value)


async def test_an_openpi_policy_moves_the_robot_only_as_filtered_validated_granted_segments(
    start_service, client_bus, tmp_path, endpoint
):
    await start_service(TwinService, "main")
    await start_service(ExecutorService, "main")
    await start_service(RenderService, "w0")
    tcp, goal = _toward_start((0.04, -0.03, -0.02))  # the base-frame TCP is about (-0.354, 0.006, 0.25)
    policy = ScriptedPolicy(goal, step=0.015, horizon=4, state_key="observation/state", openpi=True)
    server = OpenPIProtocolServer(policy)
    await server.start()
    project = _with_policy(
        tmp_path,
        endpoint,
        name="pi05",
        provider="openpi",
        url=server.url,
        action="ee_delta",
        chunk=3,
        max_actions=5,
        cameras=[{"key": "observation/exterior_image_1_left", "view": 1, "width": 64, "height": 48}],
        state={"observation/state": ["tcp", "gripper"], "observation/joint_position": ["joints"]},
    )
    record, kept = await _served(client_bus, project, tmp_path, server, "policy:pi05")
    assert (
        record.status == "failed"
        and record.reason == "policy pi05: step limit of 5 actions reached, the task not achieved"
    )
    assert len(kept.steps) == 5 and policy.calls == 2  # chunks of 4, 3 actions executed from each
    first = server.observations[0]
    assert first["observation/exterior_image_1_left"].shape == (48, 64, 3)
    assert first["observation/exterior_image_1_left"].dtype == np.uint8
    np.testing.assert_allclose(first["observation/state"][:3], tcp, atol=1e-4)
    assert first["observation/joint_position"].shape == (6,) and first["prompt"] == record.instruction
    versions = [s.version for s in kept.steps]
    assert versions == sorted(set(versions))  # every action a new committed state
    for step in kept.steps:
        assert step.outcome.startswith("executed action") and step.validation["ok"] and step.execution["ok"]
        assert step.candidates[0].status == "ok" and step.policy["name"] == "pi05"
        executed = np.array(step.segments[0]["waypoints"])[-1]
        np.testing.assert_allclose(executed, step.policy["target"], atol=1e-4)  # exactly the policy's target
    assert kept.steps[0].images.keys() == {"1"} and kept.steps[0].policy["query"]["shape"] == [4, 7]
    # Every step shows what the policy last saw; the second query saw the arm moved.
    assert [s.images for s in kept.steps[:3]] == [kept.steps[0].images] * 3
    assert kept.steps[3].images["1"] != kept.steps[0].images["1"] and kept.steps[3].active_views == [1]
    final = TwinState.model_validate(kept.steps[-1].state)
    moved = WORLD_BASE.T @ (np.array(final.tcp.position) - cell.ROBOT_BASE) - tcp
    assert (
        np.linalg.norm(moved) > 0.03
    )  # four executed actions of 1.5 cm toward the goal (the fifth's state: next)


async def test_a_policy_episode_re_registers_the_twin_before_every_chunk_and_never_inside_one(
    start_service, client_bus, tmp_path, endpoint
):
    # The world's reset is 10 mm and 5 degrees off the twin's (a reality gap); the sim perception source sees it.
    noisy = ("executor.sim.position_noise=0.01", "executor.sim.yaw_noise_deg=5")
    _, goal = _toward_start((0.04, -0.03, -0.02))
    policy = ScriptedPolicy(goal, step=0.015, horizon=4, state_key="state", openpi=False)
    server = OpenVLAProtocolServer(policy)
    await server.start()
    project = _with_policy(
        tmp_path,
        endpoint,
        *noisy,
        name="vla",
        provider="openvla",
        url=server.url,
        action="ee_delta",
        chunk=3,
        max_actions=5,
        state={"state": ["tcp", "gripper"]},
    )
    assert project.resync_enabled and [p.source for p in project.perception] == ["sim"]
    twin = await start_service(TwinService, "main", project)
    await start_service(ExecutorService, "main", project)
    await start_service(PerceptionService, "sim", project)
    record, kept = await _served(client_bus, project, tmp_path, server, "policy:vla")
    assert record.reason.startswith("policy vla: step limit of 5 actions"), record.reason
    assert [s.outcome.startswith("executed action") for s in kept.steps] == [True] * 5 and policy.calls == 2
    # Chunk 1 (steps 0-2) and chunk 2 (steps 3-4): a re-registration before each, none inside.
    assert [bool(s.resync) for s in kept.steps] == [True, False, False, True, False]
    first, second = kept.steps[0].resync, kept.steps[3].resync
    assert first["corrections"] and {c["source"] for c in first["corrections"]} == {"sim"}
    assert (
        first["to_version"] == first["from_version"] + 1 == kept.steps[0].version
    )  # planned on the correction
    assert second["from_version"] > kept.steps[2].version  # the state step 2 executed to
    assert second["frames"] > 0 and kept.steps[3].version == second["to_version"]
    # The twin now holds the world's poses (within the source's noise and the twin's threshold).
    assert twin.twin.version >= kept.steps[-1].version


async def test_refused_actions_and_unusable_chunks_are_the_policys_failed_steps(
    start_service, client_bus, tmp_path, endpoint, config
):
    await start_service(TwinService, "main")
    # The executor's own workspace box ends 2 cm above the start pose: a motion the twin allows, the robot refuses.
    boxed = config.model_copy(
        update={
            "executor": config.executor.model_copy(update={"workspace": WorkspaceBox(max=(0.55, 0.30, 0.97))})
        }
    )
    await start_service(ExecutorService, "main", boxed)
    down = np.array([0.0, 0.0, -0.4, 0.0, 0.0, 0.0, 0.0], dtype=np.float32)  # 40 cm down: through the table
    up = np.array([0.0, 0.0, 0.06, 0.0, 0.0, 0.0, 0.0], dtype=np.float32)  # out of the executor's box
    small = down * 0.05  # 2 cm down: allowed
    turn = np.array(
        [0.0, 0.0, 0.0, 0.0, 0.0, 2.5, 0.0], dtype=np.float32
    )  # 143 deg about z: over the twin's 120
    handler = Scripted(down, [small, down], up, small, turn, np.array([math.nan] * 7), 3.0)
    server = OpenVLAProtocolServer(handler)
    await server.start()
    project = _with_policy(
        tmp_path,
        endpoint,
        name="vla",
        provider="openvla",
        url=server.url,
        action="ee_delta",
        chunk=2,
        timeout_s=0.5,
        max_failures=3,
        state={"state": ["tcp"]},
    )
    record, kept = await _served(client_bus, project, tmp_path, server, "policy:vla")
    outcomes = [s.outcome for s in kept.steps]
    assert outcomes[0].startswith("filter refused action 0 of chunk 1 of policy vla: prefix:")
    assert outcomes[1].startswith("executed action 0 of chunk 2")
    assert outcomes[2].startswith("filter refused action 1 of chunk 2 of policy vla: prefix:")
    assert (
        outcomes[3].startswith("executor refused action 0 of chunk 3: ")
        and "the twin is back at v" in outcomes[3]
    )
    assert outcomes[4].startswith("executed action 0 of chunk 4")  # planned from the restored state
    assert outcomes[5] == (
        "filter refused action 0 of chunk 5 of policy vla: a turn of 143.2 deg exceeds the twin's per-segment "
        "limit (it would turn 120.0 deg)"
    )
    assert "holds nan at dimension 0" in outcomes[6]
    assert "no actions within 0.5 s" in outcomes[7]
    assert len(outcomes) == 8
    assert record.status == "failed"
    assert record.reason.startswith(
        "policy vla: 3 actions in a row refused or failed; the last: policy vla gave"
    )
    for index in (0, 2):  # refused by the filter: nothing validated, nothing executed
        assert not kept.steps[index].validation and not kept.steps[index].execution
    refused = kept.steps[3]
    assert refused.validation["ok"] and refused.execution == {
        "ok": False, "reason": refused.execution["reason"], "code": "refused", "twin_restored": True,
    }  # fmt: skip
    # A refusal moves nothing: the next step plans from the state before it, the twin at that version.
    assert kept.steps[2].version == kept.steps[3].version == kept.steps[4].version < kept.steps[5].version
    assert report.categorize(kept)[0] == "policy — no usable action"


# ------------------------------------------------------------------------------------------ the benchmark
AG = [sys.executable, "-m", "services.cli"]


async def _ag(*argv: str) -> tuple[int, str, str]:
    process = await asyncio.create_subprocess_exec(
        *AG, *argv, env=subprocess_env(), stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
    )
    out, err = await asyncio.wait_for(process.communicate(), 300)
    return process.returncode or 0, out.decode(), err.decode()


@pytest.mark.slow
@pytest.mark.parametrize("protocol", ["openpi", "openvla"])
async def test_bench_tasks_reports_a_policy_row_beside_full_against_a_local_protocol_server(
    tmp_path, protocol
):
    """``ag bench tasks`` reports a policy row beside full against a local openpi/OpenVLA protocol server.
    Slow: ag bench tasks end to end (a cell of service processes) with a protocol server."""
    openpi = protocol == "openpi"
    policy = ScriptedPolicy(
        (-0.30, 0.0, 0.20), step=0.02, horizon=3, state_key="observation/state", openpi=openpi
    )
    server = OpenPIProtocolServer(policy) if openpi else OpenVLAProtocolServer(policy)
    await server.start()
    table = (
        f'policies=[{{name = "pi05", provider = "{protocol}", url = "{server.url}", action = "ee_delta", '
        'chunk = 2, max_actions = 4, state = {"observation/state" = ["tcp", "gripper"]}}]'
    )
    common = [
        "--tasks",
        "sponge_stacking",
        "--episodes",
        "1",
        "--workers",
        "1",
        "--no-render",
        "--set",
        table,
    ]
    try:
        code, _, err = await _ag("bench", "tasks", "--variants", "full,policy:nosuch", *common)
        assert code == 2 and "--variants: unknown ['policy:nosuch']" in err
        seeing = table.replace("max_actions = 4,", 'max_actions = 4, cameras = [{key = "image", view = 1}],')
        code, _, err = await _ag("bench", "tasks", "--variants", "policy:pi05", *common[:-1], seeing)
        assert code == 2 and "--no-render: ['policy:pi05'] observe camera views" in err
        code, out, err = await _ag(
            "bench", "tasks", "--variants", "full,policy:pi05", *common,
            "--set", "planner.max_steps=3", "--json", "--out", str(tmp_path),
        )  # fmt: skip
    finally:
        await server.stop()
    assert code == 0, err[-3000:]
    rows = {row["variant"]: row for row in json.loads(out.splitlines()[-1])["results"]}
    assert rows.keys() == {"full", "policy:pi05"}
    assert rows["policy:pi05"]["episodes"] == 1 and rows["policy:pi05"]["successes"] == 0
    assert policy.calls == 2  # 4 actions, 2 from each chunk of 3
    seen = server.observations if isinstance(server, OpenPIProtocolServer) else server.payloads
    assert [o["observation/state"].shape for o in seen] == [(7,), (7,)]
    markdown = (tmp_path / "report.md").read_text()
    assert "## Table I shape — full, policy:pi05, evaluators oracle" in markdown
    assert (
        "| AntiGrounding (full) | 0/1 |" in markdown and "| VLA policy pi05 (policy:pi05) | 0/1 |" in markdown
    )
    with EpisodeStore.existing(tmp_path / "episodes.sqlite") as store:
        episode = next(store.require(r.id) for r in store.list() if r.variant == "policy:pi05")
    assert [s.outcome.split(" of chunk")[0] for s in episode.steps] == [
        "executed action 0", "executed action 1", "executed action 0", "executed action 1",
    ]  # fmt: skip
    assert episode.reason == "policy pi05: step limit of 4 actions reached, the task not achieved"
    assert report.categorize(episode)[0] == "step limit"


def test_the_example_policies_in_the_default_config_validate_and_none_is_configured():
    text = (PROJECT_ROOT / "configs" / "default.toml").read_text()
    block = text.split("# --- example policies\n", 1)[1].split("# --- end of example policies", 1)[0]
    uncommented = "\n".join(
        line[2:] if line.startswith("# ") else line.lstrip("#") for line in block.splitlines()
    )
    tables = tomllib.loads(uncommented)["policies"]
    project = validate(
        ProjectConfig, {"evaluators": [{"name": "oracle", "provider": "oracle"}], "policies": tables}, "d"
    )
    assert [(p.name, p.provider, p.action) for p in project.policies] == [
        ("pi05", "openpi", "joint_position"),
        ("openvla", "openvla", "ee_delta"),
        ("openvla-oft", "openvla", "ee_delta"),
    ]
    assert project.policy("openvla").endpoint == "http://gpu-host:8000/act"
    assert validate(ProjectConfig, read_toml(PROJECT_ROOT / "configs" / "default.toml"), "d").policies == []


# ------------------------------------------------------------------------------------------- the REST API
async def test_the_api_offers_configured_policies_and_refuses_an_unconfigured_one(
    start_service, tmp_path, endpoint
):
    project = _with_policy(
        tmp_path, endpoint, name="pi05", provider="openpi", url="ws://127.0.0.1:9", action="ee_delta"
    )
    control = await start_service(ControlService, "main", project)
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{control.port}", timeout=10) as client:
        refused = await client.post("/episodes", json={"task": "sponge_stacking", "variant": "policy:nosuch"})
        assert refused.status_code == 422
        assert (
            refused.json()["detail"]
            == "variant: no policy named 'nosuch' is configured (configured: ['pi05'])"
        )
        malformed = await client.post("/episodes", json={"task": "sponge_stacking", "variant": "policy:"})
        assert malformed.status_code == 422 and "is not a variant" in malformed.json()["detail"]
        page = (await client.get("/")).text
        assert '"variants": ["full", "svt", "mvecw", "vgtg", "rcrm", "pivot", "policy:pi05"]' in page
        schema = (await client.get("/openapi.json")).json()["components"]["schemas"]["EpisodeRequest"]
        assert "policy:" in schema["properties"]["variant"]["pattern"]


def test_a_proposal_with_its_own_orientation_ends_there_instead_of_at_the_stages_target():
    twin = DigitalTwin(TwinConfig(), "c0", b"0123456789abcdef0123456789abcdef")
    try:
        reset = twin.reset("ep", "sponge_stacking", 0)
        here, turned = np.array(reset.state.tcp.position), np.array(reset.state.tcp.orientation)
        turned = quat_multiply(quat_from_axis_angle((0.0, 0.0, 1.0), 0.3), turned)
        reply = twin.filter(
            FilterRequest(
                episode_id="ep",
                version=reset.state.version,
                stage=0,
                proposals=[
                    Proposal(id=1, target=tuple(here + [0.0, 0.0, -0.02]), orientation=tuple(turned)),
                    Proposal(id=2, target=tuple(here + [0.0, 0.0, -0.02])),
                ],
            )
        )
    finally:
        twin.close()
    own, kept = (o.segment for o in reply.outcomes)
    assert own is not None and kept is not None
    assert quat_angle(own.orientations[-1], turned) < 1e-6
    # The one without its own orientation turns toward the stage's target (the grasp alignment), not to the policy's.
    target = np.array(reply.orientation_target)
    start = np.array(reset.state.tcp.orientation)
    assert quat_angle(kept.orientations[-1], target) < quat_angle(start, target)
    assert quat_angle(kept.orientations[-1], turned) > 1e-3


@pytest.mark.parametrize(
    ("last", "category"),
    [
        pytest.param(
            "filter refused action 0 of chunk 3 of policy p: prefix:collision:table@4", "refused", id="filter"
        ),
        pytest.param(
            "validation rejected action 1 of chunk 3 of policy p: dropped:sponge", "refused", id="gate"
        ),
        pytest.param(
            "executor refused action 0 of chunk 3: outside the box; the twin is back at v4",
            "refused",
            id="exec",
        ),
        pytest.param(
            "policy p gave no action: policy p at ws://h:1: no actions within 30 s", "no usable", id="server"
        ),
    ],
)
def test_failed_policy_episodes_are_categorized_by_their_last_step(last, category):
    steps = [
        StepRecord(
            index=i, stage=0, stage_name="grasp", stage_step=i, count=1, radius=0, theta_deg=0, version=1
        )
        for i in range(3)
    ]
    steps[-1].outcome = last
    record = EpisodeRecord(
        id="e", task="sponge_stacking", instruction="", seed=0, variant="policy:p", evaluators=["oracle"],
        backend="sim", status="failed", created_at=0, steps=steps,
        reason=f"policy p: 3 actions in a row refused or failed; the last: {last}",
    )  # fmt: skip
    expected = {
        "refused": "policy — actions refused by the filter or gate",
        "no usable": "policy — no usable action",
    }[category]
    assert report.categorize(record) == (expected, 2)
