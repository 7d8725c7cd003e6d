"""``ag export EPISODE [--out DIR] [--config FILE]``: one episode of the store as a self-contained folder.

    <out>/<episode>/episode.json     the episode record with every step (what the REST API serves)
    <out>/<episode>/events.jsonl     its events, one JSON object per line
    <out>/<episode>/images/          every stored image the steps name, under its content-addressed name

The folder is what replay and offline prompt refinement read; it holds names of evaluators, never their keys.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from services.config import load_project_config
from services.control.store import EpisodeStore
from shared.config import resolve_path
from shared.errors import AGError


def export_episode(store: EpisodeStore, episode_id: str, out: Path) -> Path:
    record = store.get(episode_id)
    if record is None:
        raise AGError(f"no episode {episode_id!r} in {store.path}")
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
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    parser.add_argument("episode", help="episode id")
    parser.add_argument(
        "--out", default="exports", help="folder to write <episode>/ into (default ./exports)"
    )
    parser.add_argument(
        "--config", help="config file naming the store (default: $AG_CONFIG or configs/default.toml)"
    )
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    try:
        config, _ = load_project_config(args.config, args.set)
        store = EpisodeStore(resolve_path(config.control.store))
        try:
            folder = export_episode(store, args.episode, Path(args.out))
        finally:
            store.close()
    except AGError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(folder)
    return 0
