"""``ag bench filter``: how long the twin's feasibility filter takes for one planning step.

    ag bench filter [--json] [--runs 40] [--candidates 8] [--waypoints 20]

A cluttered scene (the waste-sorting task's bins and objects plus ten more boxes, cylinders and tape rolls around
the workspace), the TCP just above the clutter, and ``--candidates`` proposals whose segments have ``--waypoints``
waypoints each, in seeded directions (some end in collisions and are cut to prefixes, as in real steps). Reported:
the median wall time of ``DigitalTwin.filter`` over ``--runs`` runs (``filter_ms``), the waypoints actually swept
per run, and for reference the median time to validate one 20-waypoint segment with physics (``validate_ms``; the
state is restored between runs). A benchmark, not a test: timings on shared machines are noisy.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import numpy as np

from services.cli.common import (
    EXIT_OK,
    add_config_args,
    load_average,
    load_config,
    provenance,
    run,
    tool_parser,
)
from services.twin.twin import DigitalTwin
from shared import tasks
from shared.errors import AGError
from shared.geometry import quat_from_yaw
from shared.messages import BodySpec, FilterRequest, Pose, Proposal, ValidateRequest
from shared.sim import assets, cell

_SECRET = b"bench-only-secret-" + b"0" * 16


def cluttered_scene(seed: int = 0) -> tuple[tasks.TaskSpec, object]:
    task = tasks.load_task("waste_sorting")
    scene = task.reset(seed)
    rng = np.random.default_rng(seed)
    clutter: list[BodySpec] = []
    spots = [
        (-0.32, -0.15),
        (-0.3, 0.0),
        (-0.06, 0.04),
        (0.3, -0.15),
        (0.32, 0.0),
        (0.05, -0.2),
        (-0.18, -0.2),
        (0.2, -0.2),
        (0.0, 0.2),
        (0.38, 0.2),
    ]
    for k, (x, y) in enumerate(spots):
        yaw = float(rng.uniform(-math.pi, math.pi))
        kind = k % 3
        if kind == 0:
            size = [0.06, 0.04, float(rng.uniform(0.03, 0.08))]
            body = BodySpec(
                name=f"box_{k}",
                shape="box",
                size=size,
                mass=0.1,
                pose=Pose(
                    position=(x, y, cell.TABLE_HEIGHT + size[2] / 2), orientation=tuple(quat_from_yaw(yaw))
                ),
            )
        elif kind == 1:
            height = float(rng.uniform(0.04, 0.1))
            body = BodySpec(
                name=f"can_{k}",
                shape="cylinder",
                size=[0.03, height],
                mass=0.1,
                pose=Pose(position=(x, y, cell.TABLE_HEIGHT + height / 2)),
            )
        else:
            body = BodySpec(
                name=f"tape_{k}",
                shape="compound",
                size=[0.036, 0.026],
                envelope="cylinder",
                mass=0.06,
                parts=assets.ring(0.036, 0.024, 0.026),
                pose=Pose(position=(x, y, cell.TABLE_HEIGHT + 0.013)),
            )
        clutter.append(body)
    return task, scene.model_copy(update={"bodies": scene.bodies + clutter})


def proposals(
    origin: np.ndarray, count: int, waypoints: int, spacing: float, rng: np.random.Generator
) -> list[Proposal]:
    length = spacing * (waypoints - 1) * 0.999  # exactly ``waypoints`` waypoints at the twin's spacing
    out = []
    for k in range(count):
        direction = rng.normal(size=3)
        direction[2] = -abs(direction[2]) * 0.6  # mostly sideways and down, into the clutter
        direction /= np.linalg.norm(direction)
        out.append(Proposal(id=k + 1, target=tuple(float(v) for v in origin + length * direction)))
    return out


def _setup(twin: DigitalTwin, candidates: int, waypoints: int) -> FilterRequest:
    """The cluttered scene with the TCP brought down among the clutter (through the twin), and the request."""
    task, scene = cluttered_scene()
    twin.start("bench", task, scene)  # type: ignore[arg-type]
    here = np.array(twin.snapshot().tcp.position)
    low = FilterRequest(
        episode_id="bench",
        version=twin.version,
        stage=0,
        proposals=[Proposal(id=1, target=(here[0], here[1] - 0.1, 0.84))],
    )
    outcome = twin.filter(low).outcomes[0]
    if outcome.segment is not None:
        twin.validate(ValidateRequest(episode_id="bench", version=twin.version, segment=outcome.segment))
    origin = np.array(twin.snapshot().tcp.position)
    rng = np.random.default_rng(1)
    return FilterRequest(
        episode_id="bench",
        version=twin.version,
        stage=0,
        proposals=proposals(origin, candidates, waypoints, twin.config.waypoint_spacing, rng),
    )


def main(argv: list[str], prog: str = "ag bench filter") -> int:
    parser = tool_parser(prog, __doc__)
    add_config_args(parser)
    parser.add_argument("--json", action="store_true", help='print {"filter_ms": ..., ...}')
    parser.add_argument("--runs", type=int, default=40, help="filter requests measured")
    parser.add_argument("--candidates", type=int, default=8, help="candidates per request")
    parser.add_argument("--waypoints", type=int, default=20, help="waypoints per candidate")
    args = parser.parse_args(argv)
    if args.runs < 1 or not 1 <= args.candidates <= 64 or args.waypoints < 2:
        parser.error("--runs >= 1, 1 <= --candidates <= 64, --waypoints >= 2")
    return run(prog, lambda: _bench(args, argv))


def _bench(args: argparse.Namespace, argv: list[str]) -> int:
    config = load_config(args)[0].twin
    twin = DigitalTwin(config, "bench", _SECRET)
    try:
        request = _setup(twin, args.candidates, args.waypoints)
        for _ in range(3):
            twin.filter(request)
        times = []
        for _ in range(args.runs):
            started = time.perf_counter()
            reply = twin.filter(request)
            times.append((time.perf_counter() - started) * 1000)
        swept = sum(len(o.segment.waypoints) if o.segment is not None else 1 for o in reply.outcomes)
        statuses = [o.status for o in reply.outcomes]
        chosen = [o.id for o in reply.outcomes if o.status == "ok"]
        validate_times = []
        for _ in range(5 if chosen else 0):
            # A fresh identical state each time: a successful validation commits and moves the robot.
            request = _setup(twin, args.candidates, args.waypoints)
            segment = next(o.segment for o in twin.filter(request).outcomes if o.id == chosen[0])
            if segment is None:
                raise AGError(
                    f"T{chosen[0]} was feasible and is not in an identical state: the filter is not deterministic"
                )
            started = time.perf_counter()
            twin.validate(ValidateRequest(episode_id="bench", version=twin.version, segment=segment))
            validate_times.append((time.perf_counter() - started) * 1000)
    finally:
        twin.close()
    result_json = {
        "filter_ms": round(statistics.median(times), 3),
        "candidates": args.candidates,
        "waypoints_per_candidate": args.waypoints,
        "waypoints_swept": swept,
        "outcomes": {s: statuses.count(s) for s in sorted(set(statuses))},
        "validate_ms": round(statistics.median(validate_times), 3) if validate_times else None,
        # what made the figure: the command and the checkout, as every bench names them (docs/results.md)
        **provenance("ag bench filter", argv),
        "loadavg": load_average(),
    }
    if args.json:
        print(json.dumps(result_json))
    else:
        print(
            f"filter: median {result_json['filter_ms']:.2f} ms for {args.candidates} candidates x {args.waypoints} "
            f"waypoints ({swept} swept; {result_json['outcomes']}), validate one segment: {result_json['validate_ms']} ms "
            "(2 shared cores: noisy)"
        )
    return EXIT_OK
