"""``ag bench physics``: what one physics step of each task's world costs, and what the water's would cost otherwise.

    ag bench physics [--tasks all] [--seed 0] [--settle 240] [--steps 240] [--json]

Each task's scene is reset (``--seed``) into the ``World`` that the twin validates with and the simulated robot
executes in, left to settle (``--settle`` steps: a second), then stepped ``--steps`` times at rest. Reported per
task: the median microseconds per ``stepSimulation`` over five blocks of steps, the bodies, the particles and the
contact points.

A scene with particles (water pouring's 120 spheres) is measured again under what-ifs that change its physics,
each alone, on a fresh world: ``solver_iterations_30`` and ``_10`` (the world uses 60), ``no_rolling_friction``
(the particles' rolling and spinning friction off) and ``half_the_particles`` (every other one removed). They are
measurements for a decision, not options of the world: each would change what the simulated water does, and so the
episodes. (Letting Bullet put bodies at rest to sleep, which PyBullet disables, was tried in whole episodes and
saved nothing: the twin puts the water back at every re-registration, which wakes it, and the executor's water is
carried in a held cup, which never sleeps.)
A benchmark, not a test: timings on shared machines are noisy.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from typing import Any

from services.cli.common import EXIT_OK, load_average, provenance, run, task_list, tool_parser
from shared import tasks
from shared.messages import SceneSpec
from shared.sim.bullet import pb
from shared.sim.world import World

BLOCKS = 5


def _solver(iterations: int) -> Callable[[World], None]:
    def change(world: World) -> None:
        pb.setPhysicsEngineParameter(numSolverIterations=iterations, physicsClientId=world.client)

    return change


def _no_rolling_friction(world: World) -> None:
    for pid in world.particle_ids:
        pb.changeDynamics(pid, -1, rollingFriction=0.0, spinningFriction=0.0, physicsClientId=world.client)


def _half_the_particles(world: World) -> None:
    for pid in world.particle_ids[1::2]:
        pb.removeBody(pid, physicsClientId=world.client)
    world.particle_ids = world.particle_ids[::2]


WHAT_IFS: dict[str, Callable[[World], None]] = {
    "solver_iterations_30": _solver(30),
    "solver_iterations_10": _solver(10),
    "no_rolling_friction": _no_rolling_friction,
    "half_the_particles": _half_the_particles,
}


def measure(
    scene: SceneSpec, settle: int, steps: int, change: Callable[[World], None] | None = None
) -> dict[str, Any]:
    world = World(scene)
    try:
        if change is not None:
            change(world)
        world.step(settle)
        block = max(1, steps // BLOCKS)
        per_step = []
        for _ in range(BLOCKS):
            started = time.perf_counter()
            world.step(block)
            per_step.append((time.perf_counter() - started) / block * 1e6)
        return {
            "us_per_step": round(statistics.median(per_step), 1),
            "bodies": pb.getNumBodies(physicsClientId=world.client),
            "particles": len(world.particle_ids),
            "contacts": len(pb.getContactPoints(physicsClientId=world.client)),
        }
    finally:
        world.close()


def main(argv: list[str], prog: str = "ag bench physics") -> int:
    parser = tool_parser(prog, __doc__)
    parser.add_argument("--tasks", default="all", help="comma-separated task names, or all")
    parser.add_argument("--seed", type=int, default=0, help="the seed every task's scene is reset with")
    parser.add_argument(
        "--settle",
        type=int,
        default=240,
        help="steps before measuring (240: a second, the reset comes to rest)",
    )
    parser.add_argument("--steps", type=int, default=240, help="physics steps measured per world")
    parser.add_argument("--json", action="store_true", help='print {"tasks": {...}, ...}')
    args = parser.parse_args(argv)
    if args.steps < BLOCKS or args.settle < 0:
        parser.error(f"--steps >= {BLOCKS}, --settle >= 0")
    return run(prog, lambda: _bench(args, argv))


def _bench(args: argparse.Namespace, argv: list[str]) -> int:
    rows: dict[str, dict[str, Any]] = {}
    for name in task_list(args.tasks):
        scene = tasks.load_task(name).reset(args.seed)
        row = measure(scene, args.settle, args.steps)
        if scene.particles is not None:
            row["what_if"] = {
                label: measure(scene, args.settle, args.steps, change) for label, change in WHAT_IFS.items()
            }
        rows[name] = row
    document = {
        "tasks": rows,
        "seed": args.seed,
        "settle": args.settle,
        "steps": args.steps,
        **provenance("ag bench physics", argv),
        "loadavg": load_average(),
    }
    if args.json:
        print(json.dumps(document))
        return EXIT_OK
    for name, row in rows.items():
        print(
            f"{name:20s} {row['us_per_step']:9.1f} us a step  ({row['bodies']} bodies, {row['particles']} particles, "
            f"{row['contacts']} contacts)"
        )
        for label, other in row.get("what_if", {}).items():
            print(f"  what if {label:22s} {other['us_per_step']:9.1f} us a step")
    print("(2 shared cores: noisy)")
    return EXIT_OK
