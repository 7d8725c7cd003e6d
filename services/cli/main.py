"""The ``ag`` command: the whole system on one machine, and the tools around it (the tools layer's entry point).

    ag up | demo | tasks                        run the system, one episode, the task list
    ag check-tasks | replay | refine | export | real2sim | home | fake-ur | policy-server
    ag vlm probe --evaluator NAME               a VLM endpoint's checks before an episode runs on it
    ag bench tasks | compare | render | latency | episode | filter | physics | rtde | api | legibility | aruco

Every command is a module of ``services.cli`` with ``main(argv, prog) -> int``, its own ``--help``, ``--config`` /
``$AG_CONFIG`` and ``--set``, and the exit codes of ``services.cli.common`` (0 ok, 1 failed, 2 bad input, 130
interrupted).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from services.cli.common import EXIT_OK, run, tool_parser
from shared import tasks

# command -> (module, one line of help)
COMMANDS = {
    "up": ("services.cli.up", "start every service on this machine until interrupted"),
    "demo": ("services.cli.demo", "ag up plus one episode through the REST API; exit 0 on success"),
    "tasks": ("", "list the tasks with their instructions"),
    "check-tasks": ("services.cli.check_tasks", "every task's scripted reference solution over seeds"),
    "vlm": (
        "services.cli.vlm",
        "ag vlm probe --evaluator NAME: what a VLM endpoint takes, what it costs, the quirks it needs",
    ),
    "replay": ("services.cli.replay", "ask an episode's recorded questions again; where decisions differ"),
    "refine": ("services.cli.refine", "fit criterion weights (and wording) to executed steps' outcomes"),
    "export": ("services.cli.export", "one episode of the store as a self-contained folder"),
    "real2sim": ("services.cli.real2sim", "check a Real2Sim scene file and print its bodies' poses"),
    "home": ("services.cli.home", "move the UR5e to a scene's start pose (moveJ; needs --yes)"),
    "fake-ur": (
        "services.cli.fake_ur",
        "a socket-level fake UR5e controller on a loopback address: the executor and ag home without a robot",
    ),
    "policy-server": (
        "services.cli.policy_server",
        "a scripted openpi or OpenVLA protocol test server for [[policies]] (not a model)",
    ),
}
BENCHES = {
    "tasks": ("services.cli.bench.tasks", "seeded episodes over tasks, variants, evaluators; the report"),
    "render": ("services.cli.bench.render", "the render farm's request-to-images latency"),
    "latency": ("services.cli.bench.latency", "a decision step's latency against its critical path"),
    "episode": ("services.cli.bench.episode", "one episode's wall time, serial against plan-ahead"),
    "filter": ("services.cli.bench.filter", "the twin's feasibility filter and validation time"),
    "physics": (
        "services.cli.bench.physics",
        "one physics step of each task's world, and the water's what-ifs",
    ),
    "legibility": (
        "services.cli.bench.legibility",
        "can a model read the views: label collisions, legible candidates, workspace framing",
    ),
    "rtde": (
        "services.cli.bench.rtde",
        "the RTDE driver's 125 Hz loop under CPU load, against the fake controller",
    ),
    "aruco": (
        "services.cli.bench.aruco",
        "pose recovery of the aruco perception source from rendered frames",
    ),
    "api": ("services.cli.bench.api", "the REST API under dashboard-like load while an episode runs"),
    "prior": (
        "services.cli.bench.prior",
        "how well each directional prior points, given the evaluators' integer answers, in a still scene",
    ),
    "compare": (
        "services.cli.bench.compare",
        "one report of several ag bench tasks runs side by side (a preset beside the defaults)",
    ),
}


def _dispatch(module: str, prog: str, argv: list[str]) -> int:
    return int(importlib.import_module(module).main(argv, prog=prog))


def _list_tasks(argv: list[str], prog: str) -> int:
    parser = tool_parser(prog, "List the tasks (configs/tasks/*.toml) with their default instructions.")
    parser.parse_args(argv)

    def body() -> int:
        for name in tasks.task_names():
            print(f"{name:<22} {tasks.load_task(name).instruction}")
        return EXIT_OK

    return run(prog, body)


def _overview() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ag",
        description="AntiGrounding: VLM-guided manipulation over Zenoh. `ag COMMAND --help` for each command.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="benchmarks (ag bench NAME):\n"
        + "\n".join(f"  {name:<12} {text}" for name, (_, text) in BENCHES.items())
        + "\n\nexit codes: 0 success, 1 the run failed, 2 bad input, 130 interrupted",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_, text) in COMMANDS.items():
        commands.add_parser(name, help=text, add_help=False)
    bench = commands.add_parser("bench", help="benchmarks (see below)")
    bench.add_argument("name", choices=sorted(BENCHES))
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "tasks":
        return _list_tasks(argv[1:], "ag tasks")
    if argv and argv[0] in COMMANDS:
        return _dispatch(COMMANDS[argv[0]][0], f"ag {argv[0]}", argv[1:])
    if len(argv) > 1 and argv[0] == "bench" and argv[1] in BENCHES:
        return _dispatch(BENCHES[argv[1]][0], f"ag bench {argv[1]}", argv[2:])
    _overview().parse_args(argv)  # --help, or a usage error (exit 2) naming the unknown command
    return EXIT_OK
