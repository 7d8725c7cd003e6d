"""Re-registration of the liquid (issue 30): the twin's water follows what the containers' scales measure.

Re-registration moves bodies; the twin's water is its own simulation of the pour, and a pour it believes 85 % done
may be 79 % done in the world. A perception source that weighs the containers (``PerceptionFrame.liquid``: the
``sim`` source's scales, or any source that publishes the readings) tells the twin each container's share of the
liquid. A container is set to the measured share when the median of the latest ``resync_window`` confident readings
of the first source by name that has them differs from the twin's share by more than ``resync_liquid_share`` (any
whole particle with ``exact``, the completion check):

- a container that holds too many particles gives up its topmost ones;
- one that holds too few takes them, lowest lattice point of its cavity first (``shared.tasks.liquid``): first
  those another container gave up, then those lying outside every container, nearest first, then the topmost of a
  container nothing weighed (the cup the robot pours from is off its scale);
- particles given up that no container takes lie on the table beside the container they left (what liquid that
  missed a bowl does).

Then the particles settle. Every change is a ``LiquidCorrection``; like a body's correction it bumps the state
version and issues a ``resync`` grant. What a scale cannot tell (where spilled liquid lies) is placed, not known:
the twin's spilled particles are a belief that only matters when the task counts them, and no task does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.messages import LiquidCorrection, PerceptionFrame, SceneSpec
from shared.settings.twin import TwinConfig
from shared.sim.world import World
from shared.tasks import TaskSpec, liquid


@dataclass(frozen=True)
class Measured:
    """A container's share of the liquid that a source's scale read consistently over the window."""

    container: str
    source: str
    share: float


def measure(frames: dict[str, list[PerceptionFrame]], container: str, config: TwinConfig) -> Measured | None:
    """The median of the latest ``resync_window`` confident readings of ``container``, from the first source by
    name that has that many; None when none has."""
    for source in sorted(frames):
        readings = [
            r.share
            for f in frames[source]
            for r in f.liquid
            if r.container == container and r.confidence >= config.resync_min_confidence
        ]
        if len(readings) >= config.resync_window:
            return Measured(container, source, float(np.median(readings[-config.resync_window :])))
    return None


def plan_liquid(
    frames: dict[str, list[PerceptionFrame]],
    believed: dict[str, float],
    count: int,
    config: TwinConfig,
    exact: bool = False,
) -> list[tuple[Measured, float]]:
    """The containers to set, each with the twin's share: measured farther than ``resync_liquid_share`` from it
    (``exact``: by a whole particle or more)."""
    out = []
    for container, share in believed.items():
        found = measure(frames, container, config)
        if found is None:
            continue
        off = abs(round(found.share * count) - round(share * count)) >= 1
        if off and (exact or abs(found.share - share) > config.resync_liquid_share):
            out.append((found, share))
    return out


def set_liquid(
    world: World, task: TaskSpec, scene: SceneSpec, plan: list[tuple[Measured, float]], settle_steps: int
) -> list[LiquidCorrection]:
    """Move the twin's particles so that every planned container holds its measured share (this module's doc)."""
    particles = world.particle_positions()
    count = len(particles)
    if not count or not plan or scene.particles is None:
        return []
    radius = scene.particles.radius
    poses = {name: world.pose(name) for name in world.movable()}
    names = liquid.containers(task, scene)
    inside = {c: liquid.holding(task, scene, poses, c, particles) for c in names}
    anywhere = np.logical_or.reduce([inside[c] for c in names]) if names else np.zeros(count, dtype=bool)
    wanted = {found.container: round(found.share * count) for found, _ in plan}
    in_unweighed = np.zeros(count, dtype=bool)  # in a container nothing weighed (the held cup, off its scale)
    for c in names:
        if c not in wanted:
            in_unweighed |= inside[c]
    unweighed = np.flatnonzero(in_unweighed)  # the topmost first: what a pour gives up first
    unweighed = unweighed[np.argsort(-particles[unweighed, 2], kind="stable")]
    given_up: list[tuple[int, str]] = []  # (particle, the container it left)
    for container, target in wanted.items():
        held = np.flatnonzero(inside[container])
        surplus = len(held) - target
        if surplus > 0:  # the topmost leave first
            top = held[np.argsort(-particles[held, 2], kind="stable")][:surplus]
            given_up += [(int(k), container) for k in top]
    moved = dict.fromkeys(wanted, 0)
    for _, container in given_up:
        moved[container] -= 1
    taken: set[int] = set()
    for container, target in wanted.items():
        missing = target - int(inside[container].sum())
        if missing <= 0:
            continue
        centre = poses[container][0] if container in poses else np.zeros(3)
        outside = np.flatnonzero(~anywhere)
        outside = outside[np.argsort(np.linalg.norm(particles[outside] - centre, axis=1), kind="stable")]
        supply = [k for k, _ in given_up if k not in taken] + [
            int(k) for k in (*outside, *unweighed) if int(k) not in taken
        ]
        free = liquid.free_lattice(task, scene, poses, container, particles, radius)
        for k, point in zip(supply[:missing], free, strict=False):
            particles[k] = point
            taken.add(k)
            moved[container] += 1
    spilled = [(k, c) for k, c in given_up if k not in taken]
    for container in dict.fromkeys(c for _, c in spilled):
        mine = [k for k, c in spilled if c == container]
        ring = liquid.table_ring(task, scene, poses, container, 3 * len(mine) + 8, radius)
        ring = liquid.unoccupied(ring, np.delete(particles, mine, axis=0), radius)
        for k, point in zip(mine, ring, strict=False):
            particles[k] = point
    world.set_particle_positions(particles)
    world.settle_particles(settle_steps)
    return [
        LiquidCorrection(
            container=found.container,
            source=found.source,
            believed=round(share, 4),
            observed=round(found.share, 4),
            moved=moved[found.container],
        )
        for found, share in plan
    ]


def believed_shares(world: World, task: TaskSpec, scene: SceneSpec) -> dict[str, float]:
    """The twin's own share of the liquid in each container."""
    poses = {name: world.pose(name) for name in world.movable()}
    return liquid.shares(task, scene, poses, world.particle_positions())
