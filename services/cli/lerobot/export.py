"""``ag export --lerobot DIR``: episodes of the store as one LeRobotDataset (dataset.py has the layouts).

Each selected episode becomes one dataset episode whose frames are at ``fps`` along what the robot did (frames.py),
whose task is the episode's instruction, and whose two cameras are drawn from the twin (cameras.py). An episode
that executed no segment has no frame and is left out (the summary counts it). ``meta/antigrounding.json`` maps
each dataset episode back to its store episode and states the conventions; the dataset card (``README.md``) says
these are simulation results where the backend was the simulated world.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.cli.lerobot import dataset
from services.cli.lerobot.cameras import base_view, render_episode
from services.cli.lerobot.frames import episode_frames
from services.control.records import EpisodeRecord
from shared.errors import ConfigError
from shared.settings.project import ProjectConfig

CARD = """---
license: apache-2.0
task_categories:
- robotics
tags:
- LeRobot
- antigrounding
- {robot_type}
{simulation_tag}configs:
- config_name: default
  data_files: data/*/*.parquet
---

This dataset was created with AntiGrounding's `ag export --lerobot` in the layout of
[LeRobot](https://github.com/huggingface/lerobot) ({version}).

{provenance}

- {episodes} episodes, {frames} frames at {fps} fps, robot `{robot_type}`; tasks: {tasks}.
- `observation.state`, `action`: float32 (7,): the six joints in rad ({joints}) and the gripper (0 open, 1
  closed). `action` at frame k is the state at frame k+1 (absolute joint positions 1/fps s later), the last frame's
  its own.
- Frames every 1/fps s along the executed segments' time laws laid end to end: the robot's standing still while
  the planner decided is not in the data; held, rejected, refused and halted steps add no frame.
- Videos ({codec}): `observation.images.base` (view {base_view} of the views file) and
  `observation.images.wrist` (the flange camera of `[render.wrist]`), {width}x{height}, drawn from the twin's
  scene at each frame.

`meta/antigrounding.json` names the store episode behind each dataset episode (seed, variant, backend, status,
who judged it).
"""


@dataclass(frozen=True)
class Options:
    fps: int = 10
    version: dataset.Version = "v3.0"
    robot_type: str = "ur5e"
    codec: str = "libsvtav1"
    width: int = 224
    height: int = 224
    base_view: int = 1


def _provenance(records: list[EpisodeRecord]) -> str:
    backends = sorted({r.backend for r in records})
    if backends == ["sim"]:
        return (
            "**Simulation results.** Every episode ran on AntiGrounding's simulated world (a perturbed PyBullet "
            "cell), not on a robot; its outcome was judged in that world. The images are renders of the planning "
            "twin, not camera frames."
        )
    return (
        f"Backends: {', '.join(backends)}. Episodes on `sim` are simulation results; on `rtde` the joint "
        "trajectory is the UR5e's executed time law, and the images are renders of the planning twin (the "
        "cell's cameras are not recorded)."
    )


def export_lerobot(
    records: list[EpisodeRecord], out: Path, options: Options, config: ProjectConfig
) -> dict[str, Any]:
    """Write ``records`` as a LeRobotDataset at ``out`` (which must not exist, or be empty); a summary back."""
    if options.width % 2 or options.height % 2:
        raise ConfigError(
            f"--size: {options.width}x{options.height}: the video's yuv420p needs an even width and height"
        )
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(f"--lerobot: {out} exists and is not an empty folder (a dataset is written whole)")
    base = base_view(config, options.base_view)
    writer = dataset.DatasetWriter(
        root=out,
        version=options.version,
        fps=options.fps,
        robot_type=options.robot_type,
        codec=options.codec,
        height=options.height,
        width=options.width,
        video_keys=["observation.images.base", "observation.images.wrist"],
    )
    kept: list[dict[str, Any]] = []
    skipped: list[str] = []
    recomputed = 0
    out.mkdir(parents=True, exist_ok=True)
    try:
        for record in records:
            frames = episode_frames(record, config, options.fps)
            if not frames.frames:
                skipped.append(record.id)
                continue
            images = render_episode(frames, config, base, options.width, options.height)
            state, action = dataset.columns(frames)
            writer.add(
                dataset.Episode(
                    frames=frames,
                    task=record.instruction,
                    state=state,
                    action=action,
                    images={
                        "observation.images.base": images["base"],
                        "observation.images.wrist": images["wrist"],
                    },
                )
            )
            recomputed += frames.timing_recomputed
            kept.append(
                {
                    "episode_index": len(kept),
                    "episode_id": record.id,
                    "task": record.task,
                    "seed": record.seed,
                    "variant": record.variant,
                    "backend": record.backend,
                    "status": record.status,
                    "judged_by": record.judged_by,
                    "run": record.run,
                    "segments": len(frames.segments),
                    "segment_steps": [s.step for s in frames.segments],
                    "frames": len(frames.frames),
                    "duration_s": frames.duration,
                    "simulation": record.backend == "sim",
                }
            )
        if not kept:
            raise ConfigError(
                f"--lerobot: none of the {len(records)} selected episodes executed a segment: no frame to write"
            )
        info = writer.finish()
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)  # never leave half a dataset that a loader might take as whole
        raise
    used = [r for r in records if r.id not in skipped]
    (out / "meta" / "antigrounding.json").write_text(
        json.dumps(
            {
                "source": "ag export --lerobot",
                "simulation": all(r.backend == "sim" for r in used),
                "fps": options.fps,
                "codec": options.codec,
                "base_view": options.base_view,
                "wrist_camera": config.render.wrist.model_dump(mode="json"),
                "state": "six UR5e joints (rad, base to wrist 3) and the gripper (0 open, 1 closed)",
                "action": "the next frame's observation.state (absolute joint positions and gripper); "
                "the last frame's own",
                "timeline": "executed segments' time laws end to end; idle time between segments removed",
                "timing_recomputed_segments": recomputed,
                "episodes": kept,
                "skipped_episodes": skipped,
            },
            indent=2,
        )
    )
    (out / "README.md").write_text(
        CARD.format(
            robot_type=options.robot_type,
            simulation_tag="- simulation\n" if all(r.backend == "sim" for r in used) else "",
            version=options.version,
            provenance=_provenance(used),
            episodes=info["total_episodes"],
            frames=info["total_frames"],
            fps=options.fps,
            tasks="; ".join(f"`{t}`" for t in writer.tasks),
            joints=", ".join(dataset.STATE_NAMES[:6]),
            codec={"libsvtav1": "AV1, SVT-AV1", "h264": "H.264"}.get(options.codec, options.codec),
            base_view=options.base_view,
            width=options.width,
            height=options.height,
        )
    )
    return {
        "dataset": str(out),
        "format": options.version,
        "episodes": info["total_episodes"],
        "frames": info["total_frames"],
        "skipped": skipped,
        "timing_recomputed_segments": recomputed,
    }
