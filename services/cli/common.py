"""What every ``ag`` command shares: its config flags, one exit-code convention, one error line.

Exit codes (README, "The `ag` command"):

    0    success
    1    the run failed: an episode, a benchmark's target, a service that did not come up, a robot that refused
    2    bad input: a bad flag, config file or value, an unknown task or episode (one line names it)
    130  interrupted (Ctrl+C)

An expected error is one line on stderr, ``<prog>: error: <what>``, never a traceback. Every command takes
``--config FILE`` (default ``$AG_CONFIG``, else ``configs/default.toml``) and ``--set KEY=VALUE``.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shared.config import PROJECT_ROOT, resolve_path
from shared.errors import AGError, TaskError

# Imported where used: a light tool (the fake UR controller) starts without the settings' models.
if TYPE_CHECKING:
    from services.control.store import EpisodeStore
    from shared.settings.project import ProjectConfig

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
# Where ag bench tasks keeps its runs (var/bench/<run id>/, var/bench/latest -> the newest).
BENCH_DIR = PROJECT_ROOT / "var" / "bench"


def tool_parser(prog: str, doc: str | None) -> argparse.ArgumentParser:
    """A parser whose description is the module docstring's first paragraph and whose epilog is the rest."""
    head, _, rest = (doc or "").strip().partition("\n\n")
    return argparse.ArgumentParser(
        prog=prog,
        description=head,
        epilog=rest or None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


def add_config_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="TOML config file (default: $AG_CONFIG, else configs/default.toml)")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key with a TOML value (repeatable)",
    )


def load_config(args: argparse.Namespace, extra: Sequence[str] = ()) -> tuple[ProjectConfig, Path]:
    """The config of ``--config``/``$AG_CONFIG``, with the tool's own ``extra`` overrides, then the user's ``--set``."""
    from shared.settings.project import load_project_config

    return load_project_config(args.config, [*extra, *args.set])


def add_store_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--store", help="episode store (default: [control] store of the config)")


def read_store(args: argparse.Namespace, config: ProjectConfig) -> EpisodeStore:
    """The episode store of ``--store`` (or the config's), opened for reading: it must exist, nothing is changed."""
    from services.control.store import EpisodeStore

    return EpisodeStore.existing(resolve_path(args.store or config.control.store))


def task_list(spec: str) -> list[str]:
    """A ``--tasks`` value: ``all`` (every task file) or comma-separated names, each loaded once here so that an
    unknown one is bad input (exit 2, naming it and the known ones) before anything runs."""
    from shared import tasks  # imported where used: a light tool starts without the task files' models

    names = tasks.task_names() if spec == "all" else [n.strip() for n in spec.split(",") if n.strip()]
    if not names:
        raise TaskError(f"--tasks {spec!r}: no task named (comma-separated names, or all)")
    for name in names:
        tasks.load_task(name)
    return names


def run(prog: str, body: Callable[[], int]) -> int:
    """Run a command's body under the exit-code convention."""
    try:
        return body()
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except AGError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return exc.exit_code


def print_result(result: dict[str, Any], as_json: bool) -> None:
    """A benchmark's result on stdout: one JSON object (``--json``), or one ``key: value`` line per field."""
    print(json.dumps(result) if as_json else "\n".join(f"{key}: {value}" for key, value in result.items()))


def provenance(prog: str, argv: list[str]) -> dict[str, Any]:
    """What made a result: the command as typed (``prog`` and its arguments) and the checkout it ran on."""
    return {"command": f"{prog} {shlex.join(argv)}", **source_revision()}


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages, as a result records them beside its timings."""
    return [round(x, 2) for x in os.getloadavg()]


def source_revision() -> dict[str, Any]:
    """The code a result came from: the checkout's commit and whether its tracked files had changes (a result of a
    dirty tree names a commit it does not exactly come from). Empty outside a git checkout."""
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=PROJECT_ROOT,
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=PROJECT_ROOT,
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return {}
    return {"commit": commit, "dirty": bool(status.strip())}
