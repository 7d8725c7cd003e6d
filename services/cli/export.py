"""``ag export EPISODE``: one episode of the store as a self-contained folder, a Rerun recording, or episodes as a
LeRobotDataset.

    ag export EPISODE [--out DIR] [--rerun FILE.rrd] [--store PATH] [--config FILE] [--set KEY=VALUE]
    ag export --lerobot DIR [--episodes ID,... | --run RUN_ID|latest] [--only STATUS] [--fps 10]
        [--format v3.0|v2.1] [--robot-type ur5e] [--vcodec libsvtav1|h264] [--size 224x224] [--base-view 1]

    <out>/<episode>/episode.json     the episode record with every step (what the REST API serves)
    <out>/<episode>/events.jsonl     its events, one JSON object per line
    <out>/<episode>/images/          every stored image the steps name, under its content-addressed name

The folder is what replay and offline prompt refinement read; it holds names of evaluators, never their keys.

``--rerun FILE.rrd`` writes the episode as a Rerun recording instead (services/control/recording.py lists its
entities): open it with ``rerun FILE.rrd`` (the viewer ships with ``rerun-sdk``).

``--lerobot DIR`` writes the selected episodes (all of the store's by default; ``--run latest``: the newest
``ag bench tasks`` run, read from its own store under var/bench/ unless ``--store`` is given) as one LeRobotDataset:
frames every 1/fps s along what the robot executed, ``observation.state`` and ``action`` (six joints and the
gripper, float32; the action is the next frame's state), the base and wrist cameras as videos, lerobot's stats
(services/cli/lerobot/).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from services.cli.common import (
    BENCH_DIR,
    EXIT_OK,
    add_config_args,
    add_store_arg,
    load_config,
    read_store,
    run,
    tool_parser,
)
from services.control.records import EpisodeRecord
from services.control.store import EpisodeStore
from shared.config import resolve_path
from shared.errors import ConfigError, NotFoundError
from shared.settings.project import ProjectConfig


def export_episode(store: EpisodeStore, episode_id: str, out: Path) -> Path:
    record = store.require(episode_id)
    folder = out / episode_id
    images = folder / "images"
    images.mkdir(parents=True, exist_ok=True)
    for step in record.steps:
        for name in step.images.values():
            source = store.image_path(name)
            if source is not None:
                shutil.copyfile(source, images / name)
    (folder / "episode.json").write_text(record.model_dump_json(indent=2))
    with (folder / "events.jsonl").open("w") as handle:
        for event in store.events(episode_id):
            handle.write(json.dumps(event.model_dump(mode="json")) + "\n")
    return folder


def _run_id(run: str) -> str:
    """``latest``: the run var/bench/latest points at (``ag bench tasks`` keeps it)."""
    if run != "latest":
        return run
    latest = BENCH_DIR / "latest"
    if not latest.is_symlink():
        raise NotFoundError(f"--run latest: no benchmark run yet ({latest} does not exist)")
    return latest.readlink().name


def _selected(args: argparse.Namespace, config: ProjectConfig) -> tuple[EpisodeStore, list[EpisodeRecord]]:
    """The store and the episodes ``--episodes`` / ``--run`` / ``--only`` select, oldest first."""
    run = _run_id(args.run) if args.run else None
    path = args.store or (BENCH_DIR / run / "episodes.sqlite" if run else None)
    if path is None or (args.store is None and not Path(path).is_file()):
        path = config.control.store
    store = EpisodeStore.existing(resolve_path(str(path)))
    try:
        if args.episodes:
            records = [store.require(e) for e in (x.strip() for x in args.episodes.split(",")) if e]
        else:
            heads = sorted(store.list(limit=10**6), key=lambda r: r.created_at)
            records = [store.require(r.id) for r in heads if run is None or r.run == run]
        if args.only:
            records = [r for r in records if r.status == args.only]
    except BaseException:
        store.close()
        raise
    if not records:
        store.close()
        chosen = ", ".join(
            part
            for part in (
                f"--episodes {args.episodes}" if args.episodes else "",
                f"--run {run}" if run else "",
                f"--only {args.only}" if args.only else "",
            )
            if part
        )
        raise ConfigError(
            f"--lerobot: no episode selected in {store.path} ({chosen or 'the store is empty'})"
        )
    return store, records


def _size(text: str) -> tuple[int, int]:
    width, _, height = text.lower().partition("x")
    if not (width.isdigit() and height.isdigit()) or not (
        64 <= int(width) <= 1280 and 64 <= int(height) <= 1280
    ):
        raise ConfigError(f"--size {text!r}: WIDTHxHEIGHT, each 64-1280 px (e.g. 224x224)")
    return int(width), int(height)


def _lerobot(args: argparse.Namespace, config: ProjectConfig) -> int:
    from services.cli.lerobot.export import Options, export_lerobot  # PyAV only where asked for

    if not 1 <= args.fps <= 120:
        raise ConfigError(f"--fps {args.fps}: a frame rate from 1 to 120 frames per second")
    if not args.robot_type.strip():
        raise ConfigError("--robot-type: a robot type name (e.g. ur5e)")
    width, height = _size(args.size)
    options = Options(
        fps=args.fps, version=args.format, robot_type=args.robot_type, codec=args.vcodec, width=width,
        height=height, base_view=args.base_view,
    )  # fmt: skip
    store, records = _selected(args, config)
    with store:
        summary = export_lerobot(records, Path(args.lerobot), options, config)
    print(json.dumps(summary))
    return EXIT_OK


def main(argv: list[str], prog: str = "ag export") -> int:
    parser = tool_parser(prog, __doc__)
    parser.add_argument("episode", nargs="?", help="episode id (not with --lerobot)")
    parser.add_argument(
        "--out", default="exports", help="folder to write <episode>/ into (default ./exports)"
    )
    parser.add_argument("--rerun", metavar="FILE.rrd", help="write a Rerun recording of the episode instead")
    lerobot = parser.add_argument_group("LeRobot dataset (--lerobot DIR)")
    lerobot.add_argument(
        "--lerobot", metavar="DIR", help="write the selected episodes as a LeRobotDataset in DIR"
    )
    lerobot.add_argument("--episodes", metavar="ID,...", help="these episodes (default: every episode)")
    lerobot.add_argument("--run", metavar="RUN_ID", help="the episodes of one ag bench tasks run ('latest')")
    lerobot.add_argument(
        "--only",
        choices=["succeeded", "completed", "failed", "aborted", "interrupted"],
        help="only this status",
    )
    lerobot.add_argument(
        "--fps", type=int, default=10, help="frames per second along the motion (default 10)"
    )
    lerobot.add_argument("--format", choices=["v3.0", "v2.1"], default="v3.0", help="lerobot's layout")
    lerobot.add_argument("--robot-type", default="ur5e", help="info.json robot_type (default ur5e)")
    lerobot.add_argument(
        "--vcodec",
        choices=["libsvtav1", "h264"],
        default="libsvtav1",
        help="AV1 (lerobot's default) or H.264",
    )
    lerobot.add_argument("--size", default="224x224", help="camera images WIDTHxHEIGHT (default 224x224)")
    lerobot.add_argument("--base-view", type=int, default=1, help="the views file's view for the base camera")
    add_store_arg(parser)
    add_config_args(parser)
    args = parser.parse_args(argv)
    if args.lerobot and (args.episode or args.rerun):
        parser.error("--lerobot takes its episodes from --episodes/--run, not EPISODE, and not with --rerun")
    if not args.lerobot and not args.episode:
        parser.error("an EPISODE id, or --lerobot DIR")
    if args.episodes and args.run:
        parser.error("--episodes or --run, not both")

    def body() -> int:
        config, _ = load_config(args)
        if args.lerobot:
            return _lerobot(args, config)
        with read_store(args, config) as store:
            if args.rerun:
                try:  # rerun-sdk only where asked for
                    from services.control.recording import write_recording
                except ModuleNotFoundError as exc:
                    raise ConfigError(
                        f"--rerun needs rerun-sdk ({exc.name} is not installed): ./deploy/install.sh installs it"
                    ) from exc
                print(write_recording(store.require(args.episode), store.image_path, Path(args.rerun)))
            else:
                print(export_episode(store, args.episode, Path(args.out)))
        return EXIT_OK

    return run(prog, body)
