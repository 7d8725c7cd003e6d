"""``ag export EPISODE``: one episode of the store as a self-contained folder.

    ag export EPISODE [--out DIR] [--rerun FILE.rrd] [--store PATH] [--config FILE] [--set KEY=VALUE]

    <out>/<episode>/episode.json     the episode record with every step (what the REST API serves)
    <out>/<episode>/events.jsonl     its events, one JSON object per line
    <out>/<episode>/images/          every stored image the steps name, under its content-addressed name

The folder is what replay and offline prompt refinement read; it holds names of evaluators, never their keys.

``--rerun FILE.rrd`` writes the episode as a Rerun recording instead (services/control/recording.py lists its
entities): open it with ``rerun FILE.rrd`` (the viewer ships with ``rerun-sdk``).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from services.cli.common import (
    EXIT_OK,
    add_config_args,
    add_store_arg,
    load_config,
    read_store,
    run,
    tool_parser,
)
from services.control.store import EpisodeStore
from shared.errors import ConfigError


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


def main(argv: list[str], prog: str = "ag export") -> int:
    parser = tool_parser(prog, __doc__)
    parser.add_argument("episode", help="episode id")
    parser.add_argument(
        "--out", default="exports", help="folder to write <episode>/ into (default ./exports)"
    )
    parser.add_argument("--rerun", metavar="FILE.rrd", help="write a Rerun recording of the episode instead")
    add_store_arg(parser)
    add_config_args(parser)
    args = parser.parse_args(argv)

    def body() -> int:
        config, _ = load_config(args)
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
