"""``ag up``: every service of the cell on this machine, each its own process, until Ctrl+C (or SIGTERM).

    ag up [--config FILE] [--port 8080] [--set KEY=VALUE ...] [--ready-timeout 120]

The one-machine equivalent of ``docker compose up`` (``services.cli.supervisor``): ``ag`` plays the Zenoh router's
part, listening on ``[zenoh] connect``; twin, executor, fusion, control, one evaluator worker per ``[[evaluators]]``
entry and ``[render] workers`` render workers dial it. A fresh validation-token secret goes to the twin and the
executor only. Stateless workers (render, evaluator, fusion) that die are started again.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
from pathlib import Path

from services.cli.common import EXIT_OK, add_config_args, run, tool_parser
from services.cli.supervisor import Supervisor
from shared.logging import setup_logging
from shared.settings.project import ProjectConfig, load_project_config


def add_system_args(parser: argparse.ArgumentParser) -> None:
    add_config_args(parser)
    parser.add_argument("--port", type=int, help="REST API port (overrides [control] port)")
    parser.add_argument(
        "--ready-timeout", type=float, default=120.0, help="seconds to wait for every service"
    )


def system_overrides(args: argparse.Namespace) -> list[str]:
    """The ``--set`` list every child gets: the user's, and ``--port`` as ``control.port``."""
    return [*args.set, *([f"control.port={args.port}"] if args.port is not None else [])]


def install_stop(stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)


async def _up(config: ProjectConfig, path: Path, overrides: list[str], ready_timeout: float) -> int:
    stop = asyncio.Event()
    install_stop(stop)
    supervisor = Supervisor(config, path, overrides)
    try:
        await supervisor.start()
        waiter = asyncio.create_task(supervisor.wait_ready(ready_timeout))
        stopper = asyncio.create_task(stop.wait())
        await asyncio.wait({waiter, stopper}, return_when=asyncio.FIRST_COMPLETED)
        if waiter.done():
            waiter.result()
            port = await supervisor.control_port()
            print(
                f"AntiGrounding is up on cell {config.cell}: REST API http://{config.control.host}:{port} "
                "(Ctrl+C stops it)",
                flush=True,
            )
            await stop.wait()
        waiter.cancel()
        stopper.cancel()
        return EXIT_OK
    finally:
        await supervisor.stop()


def main(argv: list[str], prog: str = "ag up") -> int:
    parser = tool_parser(prog, __doc__)
    add_system_args(parser)
    args = parser.parse_args(argv)

    def body() -> int:
        overrides = system_overrides(args)
        config, path = load_project_config(args.config, overrides)
        setup_logging("info", prefix="ag")
        return asyncio.run(_up(config, path.resolve(), overrides, args.ready_timeout))

    return run(prog, body)
