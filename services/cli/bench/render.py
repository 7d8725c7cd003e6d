"""``ag bench render``: request-to-images latency of the render farm, and its throughput.

    ag bench render [--workers 2] [--views 8] [--candidates 8] [--width 640 --height 480] [--repeats 15] [--json]

Starts the twin and the render workers as processes (``ag up``'s supervisor), resets a cluttered scene, filters the
candidates, then measures the wall time from one request (as fusion sends it) to all views rendered, overlaid with
every candidate (and the detail inset of ``[render.inset]``, on by default: ``--set render.inset.enabled=false``
measures without it) and PNG-encoded, spread over the workers. Prints the median and the throughput in views per second.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from services.cli.common import (
    EXIT_OK,
    add_config_args,
    load_average,
    load_config,
    print_result,
    provenance,
    run,
    tool_parser,
)
from services.cli.supervisor import Supervisor
from services.control.planner import ProposalSampler, schedule
from services.render.farm import RenderFarm
from shared import keys, tasks
from shared.bus import free_tcp_port
from shared.errors import AGError
from shared.messages import FilterRequest, Proposal, RenderRequest, ResetRequest
from shared.settings.control import PlannerConfig


async def _run(args: argparse.Namespace) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="ag-bench-") as tmp:
        overrides = [
            f'zenoh.connect=["tcp/127.0.0.1:{free_tcp_port()}"]',
            f"control.port={free_tcp_port()}",
            f'control.store="{Path(tmp) / "episodes.sqlite"}"',
            f"render.workers={args.workers}",
            f'render.renderer="{args.renderer}"',
            'log_level="warning"',
        ]
        config, path = load_config(args, overrides)
        supervisor = Supervisor(config, path.resolve(), overrides)
        await supervisor.start()
        try:
            await supervisor.wait_ready(120)
            bus = supervisor.require_hub()
            farm = RenderFarm(bus, config.render, retries=0)
            farm.watch()
            reset = await bus.request(
                keys.TWIN_RESET.key(config.cell, config.twin.instance),
                keys.TWIN_RESET,
                ResetRequest(episode_id="bench", task=args.task, seed=args.seed),
                60,
            )
            sampler = ProposalSampler(PlannerConfig())
            origin = np.array(reset.state.tcp.position)
            proposals: list[Proposal] = []
            rng = np.random.default_rng(args.seed)
            while len(proposals) < args.candidates:  # the feasible share of a few proposal rounds
                proposals += sampler.propose(origin, schedule(PlannerConfig(), 0), None, rng)
            proposals = [
                p.model_copy(update={"id": k + 1}) for k, p in enumerate(proposals[: args.candidates * 3])
            ]
            filtered = await bus.request(
                keys.TWIN_FILTER.key(config.cell, config.twin.instance),
                keys.TWIN_FILTER,
                FilterRequest(episode_id="bench", version=reset.state.version, stage=0, proposals=proposals),
                60,
            )
            segments = [o.segment for o in filtered.outcomes if o.segment is not None][: args.candidates]
            views = list(range(1, args.views + 1))
            template = RenderRequest(
                episode_id="bench",
                version=reset.state.version,
                views=views,
                segments=segments,
                width=args.width,
                height=args.height,
                marks=True,
                inset=config.render.inset.requested(),
            )
            deadline = time.monotonic() + 30
            while len(farm.workers) < args.workers:  # tokens arrive from Zenoh's thread: poll with a deadline
                if time.monotonic() > deadline:
                    raise AGError(
                        f"only {len(farm.workers)} of {args.workers} render workers announced themselves"
                    )
                await asyncio.sleep(0.05)
            await farm.render(template, views)  # warm-up: mirrors fetch the scene
            times = []
            for _ in range(args.repeats):
                t = time.perf_counter()
                images = await farm.render(template, views)
                times.append(time.perf_counter() - t)
                if len(images) != len(views):
                    raise AGError(f"got {len(images)} of {len(views)} views")
            median = statistics.median(times)
            return {
                "render_ms": round(median * 1000, 1),
                "views_per_s": round(len(views) / median, 1),
                "views": len(views),
                "candidates": len(segments),
                "workers": args.workers,
                "resolution": f"{args.width}x{args.height}",
                "renderer": args.renderer,
                "inset": config.render.inset.enabled,
                "repeats": args.repeats,
                "machine": f"{os.cpu_count()} cores",
            }
        finally:
            await supervisor.stop()


def main(argv: list[str], prog: str = "ag bench render") -> int:
    parser = tool_parser(prog, __doc__)
    add_config_args(parser)
    parser.add_argument("--workers", type=int, default=2, help="render workers")
    parser.add_argument("--views", type=int, default=8, help="views per request")
    parser.add_argument("--candidates", type=int, default=8, help="candidates drawn in every view")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--renderer", choices=["tiny", "egl", "auto"], default="tiny")
    parser.add_argument("--repeats", type=int, default=15, help="requests measured")
    parser.add_argument("--task", default="sponge_stacking", help="the task whose scene is drawn")
    parser.add_argument("--seed", type=int, default=0, help="its reset seed")
    parser.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    args = parser.parse_args(argv)
    if not (1 <= args.workers <= 32 and 1 <= args.views <= 8 and args.repeats >= 1):
        parser.error("--workers 1..32, --views 1..8, --repeats >= 1")

    def body() -> int:
        tasks.load_task(args.task)
        result = asyncio.run(_run(args))
        # what made the figure: the command and the checkout, as every bench names them (docs/results.md)
        result.update(provenance("ag bench render", argv), loadavg=load_average())
        print_result(result, args.json)
        return EXIT_OK

    return run(prog, body)
