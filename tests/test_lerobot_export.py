"""``ag export --lerobot``: a real episode (every service as a process, the simulated world) written as a
LeRobotDataset in both layouts and read back with pyarrow and PyAV; the stats against lerobot's definitions; the
wrist camera; bad input as one error line.

lerobot's own loader is not installed here (it needs torch): ``deploy/lerobot-check.sh`` runs it on an export.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from services.cli.lerobot import stats
from services.cli.lerobot.frames import episode_frames, frame_count
from services.control.records import EpisodeRecord
from services.control.store import EpisodeStore
from services.render.renderer import SceneMirror
from services.render.service import RenderService
from services.twin.service import TwinService
from shared import keys
from shared.cameras import WRIST_VIEW, load_views
from shared.config import PROJECT_ROOT
from shared.errors import RemoteError
from shared.imaging import decode_png
from shared.messages import RenderRequest, ResetRequest, SceneSpec, TwinState
from shared.settings.control import PolicyCamera
from shared.settings.project import load_project_config
from shared.sim import cell
from shared.sim.ur5e import UR5eKinematics

from .conftest import run_episode, running_system, subprocess_env

AG = [sys.executable, "-m", "services.cli"]
FPS = 10
KEYS = ("observation.images.base", "observation.images.wrist")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, EpisodeRecord]:
    """A store holding one real short episode of sponge_stacking (8 steps, the oracle, no step renders)."""
    folder = tmp_path_factory.mktemp("episode")

    async def record() -> str:
        async with running_system(folder, "planner.max_steps=8", "fusion.render=false") as (_, client, _):
            return (await run_episode(client, {"task": "sponge_stacking", "seed": 2}, timeout=240))["id"]

    episode = asyncio.run(record())
    store = folder / "episodes.sqlite"
    with EpisodeStore.existing(store) as opened:
        return store, opened.require(episode)


def _export(store: Path, out: Path, *extra: str) -> dict[str, Any]:
    result = subprocess.run(
        [
            *AG,
            "export",
            "--lerobot",
            str(out),
            "--store",
            str(store),
            "--size",
            "64x64",
            "--fps",
            str(FPS),
            *extra,
        ],
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def _durations(record: EpisodeRecord) -> list[float]:
    """The executed segments' durations from their recorded time laws (the executor's 125 Hz samples)."""
    return [
        (len(s.execution["timing"]["progress"]) - 1) * s.execution["timing"]["dt"]
        for s in record.steps
        if s.execution.get("ok") and s.execution.get("timing")
    ]


def _distance_to_path(point: np.ndarray, path: np.ndarray) -> float:
    best = math.inf
    for a, b in itertools.pairwise(path):
        ab = b - a
        f = 0.0 if not ab.any() else float(np.clip(np.dot(point - a, ab) / np.dot(ab, ab), 0, 1))
        best = min(best, float(np.linalg.norm(point - (a + f * ab))))
    return best


def _decoded(path: Path) -> tuple[list[float], list[np.ndarray]]:
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        frames = list(container.decode(stream))
        return [float(f.pts * stream.time_base) for f in frames], [
            f.to_ndarray(format="rgb24") for f in frames
        ]


@pytest.mark.slow
@pytest.mark.xdist_group("lerobot-recorded")  # one worker builds the module fixture once
def test_v3_export_follows_the_executed_motion_and_reads_back(recorded, tmp_path):
    """The LeRobot v3.0 export's frames follow the executed motion, and the dataset reads back. Slow: a whole
    recorded episode under ag up, then ag export end to end."""
    store, record = recorded
    out = tmp_path / "v3"
    summary = _export(store, out)
    durations = _durations(record)
    held = [s.index for s in record.steps if s.outcome.startswith("held")]
    assert durations and summary["episodes"] == 1 and summary["timing_recomputed_segments"] == 0
    # N executed segments of known durations: frames at k / fps over their sum, the first at 0.
    expected = math.floor(sum(durations) * FPS + 1e-9) + 1
    assert summary["frames"] == expected == frame_count(sum(durations), FPS)

    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["robot_type"] == "ur5e" and info["fps"] == FPS
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (1, expected, 1)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    assert info["features"]["observation.state"]["names"][-1] == "gripper"
    for key in KEYS:
        assert info["features"][key]["dtype"] == "video" and info["features"][key]["shape"] == [64, 64, 3]
        assert (
            info["features"][key]["info"]["video.codec"] == "av1"
            and info["features"][key]["info"]["video.fps"] == FPS
        )

    data = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    assert data.num_rows == expected
    vector = data.schema.field("observation.state").type  # datasets.Sequence(length=7) of float32
    assert pa.types.is_fixed_size_list(vector) and vector.list_size == 7 and vector.value_type == pa.float32()
    state = np.array(data["observation.state"].to_pylist(), dtype=np.float32)
    action = np.array(data["action"].to_pylist(), dtype=np.float32)
    timestamps = np.array(data["timestamp"].to_pylist(), dtype=np.float32)
    # Exactly k / fps (as float32 holds it), the indices in order, the task the instruction.
    assert np.array_equal(timestamps, (np.arange(expected) / FPS).astype(np.float32))
    assert data["frame_index"].to_pylist() == list(range(expected)) == data["index"].to_pylist()
    assert set(data["episode_index"].to_pylist()) == {0} and set(data["task_index"].to_pylist()) == {0}
    tasks = pq.read_table(out / "meta" / "tasks.parquet").to_pydict()
    assert tasks == {"task_index": [0], "__index_level_0__": [record.instruction]}
    # The action is the next frame's state; the last frame holds.
    assert np.array_equal(action[:-1], state[1:]) and np.array_equal(action[-1], state[-1])
    assert set(np.unique(state[:, 6])) <= {0.0, 1.0}

    # The joints put the TCP on the executed path (within 1 mm), and where the world's robot ended.
    config, _ = load_project_config(PROJECT_ROOT / "configs" / "default.toml", [])
    frames = episode_frames(record, config, FPS)
    kin = UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
    assert [s.step for s in frames.segments] == [s.index for s in record.steps if s.execution.get("ok")]
    assert not set(held) & {s.step for s in frames.segments}
    for frame, joints in zip(frames.frames, state, strict=True):
        tcp = kin.tcp_pose(joints[:6].astype(np.float64))[0]
        assert _distance_to_path(tcp, frame.segment.positions) < 1e-3, frame.index
    for segment in frames.segments:
        assert segment.world_tcp is not None
        assert np.linalg.norm(kin.tcp_pose(segment.joints[-1])[0] - segment.world_tcp) < 1e-3, segment.step

    episodes = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    (row,) = episodes
    assert (row["episode_index"], row["tasks"], row["length"]) == (0, [record.instruction], expected)
    assert (row["dataset_from_index"], row["dataset_to_index"], row["data/file_index"]) == (0, expected, 0)
    assert row["stats/observation.state/count"] == [expected] and len(row["stats/action/q50"]) == 7
    saved = json.loads((out / "meta" / "stats.json").read_text())
    assert np.allclose(saved["observation.state"]["mean"], state.mean(axis=0), atol=1e-6)
    assert np.allclose(saved["observation.state"]["min"], state.min(axis=0))
    assert saved["timestamp"]["count"] == [expected] and np.array(saved[KEYS[0]]["mean"]).shape == (3, 1, 1)
    for key in KEYS:
        path = out / "videos" / key / "chunk-000" / "file-000.mp4"
        pts, images = _decoded(path)
        assert len(images) == expected and images[0].shape == (64, 64, 3)
        assert np.allclose(pts, np.arange(expected) / FPS) and row[f"videos/{key}/from_timestamp"] == 0.0
        assert row[f"videos/{key}/to_timestamp"] == pytest.approx(expected / FPS)
        assert np.std(images[0]) > 5  # a scene, not a blank frame
    meta = json.loads((out / "meta" / "antigrounding.json").read_text())
    assert meta["simulation"] is True and meta["episodes"][0]["episode_id"] == record.id
    assert "Simulation results" in (out / "README.md").read_text()


@pytest.mark.slow
@pytest.mark.xdist_group("lerobot-recorded")  # one worker builds the module fixture once
def test_v21_export_has_the_layout_openpis_lerobot_reads(recorded, tmp_path):
    """Field by field against lerobot 0cf8648 (the revision openpi pins): create_empty_dataset_info,
    DEFAULT_PARQUET_PATH / DEFAULT_VIDEO_PATH, write_episode, write_task, write_episode_stats (no quantiles).

    Slow: a whole recorded episode under ag up, then ag export end to end."""
    store, record = recorded
    out = tmp_path / "v21"
    summary = _export(store, out, "--format", "v2.1", "--vcodec", "h264")
    n = summary["frames"]
    info = json.loads((out / "meta" / "info.json").read_text())
    assert set(info) == {
        "codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "total_videos",
        "total_chunks", "chunks_size", "fps", "splits", "data_path", "video_path", "features",
    }  # fmt: skip
    assert info["codebase_version"] == "v2.1" and info["total_videos"] == 2 and info["total_chunks"] == 1
    assert info["data_path"] == "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    assert (
        info["video_path"] == "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    )
    assert info["splits"] == {"train": "0:1"} and info["features"][KEYS[1]]["info"]["video.codec"] == "h264"
    assert pq.read_table(out / "data" / "chunk-000" / "episode_000000.parquet").num_rows == n
    for key in KEYS:
        pts, images = _decoded(out / "videos" / "chunk-000" / key / "episode_000000.mp4")
        assert len(images) == n and np.allclose(pts, np.arange(n) / FPS)
    lines = {
        name: [json.loads(line) for line in (out / "meta" / f"{name}.jsonl").read_text().splitlines()]
        for name in ("episodes", "tasks", "episodes_stats")
    }
    assert lines["episodes"] == [{"episode_index": 0, "tasks": [record.instruction], "length": n}]
    assert lines["tasks"] == [{"task_index": 0, "task": record.instruction}]
    (episode_stats,) = lines["episodes_stats"]
    assert episode_stats["episode_index"] == 0
    assert set(episode_stats["stats"]["action"]) == {"min", "max", "mean", "std", "count"}
    assert episode_stats["stats"]["timestamp"]["count"] == [n]
    assert len(episode_stats["stats"][KEYS[0]]["mean"]) == 3  # (3, 1, 1)


@pytest.mark.slow
@pytest.mark.xdist_group("lerobot-recorded")  # one worker builds the module fixture once
def test_the_wrist_camera_sees_what_the_base_view_does_not(recorded):
    """The wrist camera rides on the flange near the TCP and draws another picture than the base view. Slow: it
    needs the module's recorded episode (a whole system under ag up)."""
    _, record = recorded
    config, _ = load_project_config(PROJECT_ROOT / "configs" / "default.toml", [])
    mirror = SceneMirror("tiny")
    try:
        mirror.load(SceneSpec.model_validate(record.scene))
        mirror.apply(TwinState.model_validate(record.steps[0].state))
        base = mirror.draw(load_views()[1], 96, 64, [], False, []).image
        spec = mirror.wrist(config.render.wrist)
        wrist = mirror.draw(spec, 96, 64, [], False, [], tcp_ring=False).image
        # The camera rides on the flange, 8 cm off the tool axis: it is near the TCP, looking past the fingers.
        tcp = np.array(record.steps[0].state["tcp"]["position"])
        assert 0.05 < np.linalg.norm(np.array(spec.eye) - tcp) < 0.2
        assert wrist.shape == base.shape and np.std(wrist) > 5 and not np.array_equal(wrist, base)
    finally:
        mirror.close()


async def test_the_render_farm_draws_the_wrist_camera_as_view_0(start_service, client_bus):
    """A render worker answers view 0 with the flange camera (what ``[[policies]] cameras = [{ view = "wrist" }]``
    asks for), beside a view of the views file; an unknown id is refused naming the wrist's."""
    await start_service(TwinService, "main")
    await start_service(RenderService, "w0")
    reset = await client_bus.request(
        keys.TWIN_RESET.key("c0", "main"),
        keys.TWIN_RESET,
        ResetRequest(episode_id="ep1", task="sponge_stacking", seed=0),
        20.0,
    )
    request = RenderRequest(
        episode_id="ep1", version=reset.state.version, views=[WRIST_VIEW, 1], segments=[], width=96, height=64
    )
    reply = await client_bus.request(keys.RENDER_VIEWS.key("c0", "w0"), keys.RENDER_VIEWS, request, 20.0)
    wrist, base = (decode_png(image.png) for image in reply.images)
    assert [i.view for i in reply.images] == [0, 1] and wrist.shape == base.shape == (64, 96, 3)
    assert np.std(wrist) > 5 and not np.array_equal(wrist, base)
    assert PolicyCamera(key="wrist_image", view="wrist").view == WRIST_VIEW
    with pytest.raises(RemoteError) as caught:
        await client_bus.request(
            keys.RENDER_VIEWS.key("c0", "w0"),
            keys.RENDER_VIEWS,
            request.model_copy(update={"views": [9]}),
            20.0,
        )
    assert caught.value.code == "bad_request" and "wrist" in caught.value.remote_message


# ------------------------------------------------------------------------------------------- fast
def test_stats_are_lerobots_definitions():
    """min/max/mean/std/count as numpy gives them; the histogram quantiles at their sample; the aggregate of two halves equals the stats of the whole (mean, std, min, max, count)."""
    rng = np.random.default_rng(0)
    data = rng.normal(size=(400, 7)).astype(np.float32)
    whole = stats.feature_stats(data, False, "v3.0")
    assert np.allclose(whole["mean"], data.mean(axis=0), atol=1e-6) and whole["count"].tolist() == [400]
    assert np.allclose(whole["std"], data.std(axis=0), atol=1e-5)
    # A quantile is where the histogram's cumulative count reaches q * n: the ceil(q * n)-th smallest sample, to
    # within one of the 5000 bins (not numpy's interpolation between two samples).
    width = (data.max(axis=0) - data.min(axis=0)) / stats.BINS
    ordered = np.sort(data, axis=0)
    for key, q in zip(stats.QUANTILE_KEYS, stats.DEFAULT_QUANTILES, strict=True):
        assert np.all(np.abs(whole[key] - ordered[math.ceil(q * 400) - 1]) <= width * 1.001), key
    parts = [{"x": stats.feature_stats(part, False, "v3.0")} for part in (data[:150], data[150:])]
    halves = stats.aggregate(parts)["x"]
    for key in ("mean", "std", "min", "max"):
        assert np.allclose(halves[key], whole[key], atol=1e-5), key
    assert halves["count"].tolist() == [400]
    images = rng.integers(0, 256, size=(5, 3, 8, 8), dtype=np.uint8)
    image = stats.feature_stats(images, True, "v2.1")
    assert image["mean"].shape == (3, 1, 1) and set(image) == {"min", "max", "mean", "std", "count"}
    assert np.allclose(image["mean"][:, 0, 0], images.mean(axis=(0, 2, 3)) / 255)
    assert stats.sample_indices(1000)[:2] == [0, 6] and len(stats.sample_indices(50)) == 50


@pytest.mark.parametrize(
    ("flags", "named"),
    [
        pytest.param(
            ["--store", "/nonexistent/episodes.sqlite"], "/nonexistent/episodes.sqlite", id="no-store"
        ),
        pytest.param([], "no episode selected", id="empty-store"),
        pytest.param(["--fps", "0"], "--fps", id="bad-fps"),
        pytest.param(["--size", "63x64"], "--size", id="bad-size"),
        pytest.param(
            ["--only", "succeeded", "--run", "nosuchrun"], "no episode selected", id="empty-selection"
        ),
        pytest.param(["--episodes", "nosuch"], "nosuch", id="unknown-episode"),
    ],
)
def test_bad_input_is_one_error_line_exit_2(tmp_path, flags, named):
    store = tmp_path / "episodes.sqlite"
    EpisodeStore(store).close()
    with_store = flags if "--store" in flags else [*flags, "--store", str(store)]
    result = subprocess.run(
        [*AG, "export", "--lerobot", str(tmp_path / "out"), *with_store],
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert lines[0].startswith("ag export: error: ") and named in lines[0], lines
    assert not (tmp_path / "out").exists()
