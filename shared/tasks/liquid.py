"""Where a scene's liquid is: which particles each container holds, and where particles go when the twin sets a
container's liquid to what a perception source measured (issue 30: a pour is confirmed by weighing the containers,
not by the twin's own simulation of the water).

A container is a cup object of the task (a bowl is one). It holds a particle whose centre lies within its walls
and below its rim (``CupObject.holds``: the same test as the ``particles_inside`` success predicate). Particles are
placed in a cavity as the task's reset fills it: on a square lattice, layer on layer from the floor
(``cavity_lattice``); particles that leave every container lie on the table beside the one they left
(``table_ring``), which is what liquid that missed a bowl does.
"""

from __future__ import annotations

import math

import numpy as np

from shared.geometry import pose_matrix, quat_to_matrix
from shared.messages import SceneSpec
from shared.sim import cell
from shared.tasks.objects import CupObject, TaskObjects
from shared.tasks.poses import Poses, body_spec, pose_in

LATTICE_GAP = 0.0005  # metres between neighbouring particles on the lattice (they must not start in contact)
WALL_GAP = 0.001  # metres between the outermost particles and the cavity's wall
SPILL_GAP = 0.02  # metres from a container's outer wall to the ring its spilled particles lie on


def cavity_lattice(cup: CupObject, radius: float, pose: np.ndarray) -> np.ndarray:
    """(n, 3) every lattice point of the cup's cavity in the world (``pose``: the cup's 4x4), layer on layer from
    its floor, each layer's points in a fixed order: where particles of ``radius`` fit without touching."""
    pitch = 2 * radius + LATTICE_GAP
    reach = cup.inner_radius() - radius - WALL_GAP  # the cavity of a polygonal wall: its apothem
    ring = [
        (i * pitch, j * pitch)
        for i in range(-20, 21)
        for j in range(-20, 21)
        if math.hypot(i * pitch, j * pitch) <= reach
    ]
    floor = -cup.height / 2 + cup.bottom + radius + LATTICE_GAP
    local = []
    layer = 0
    while ring and floor + layer * pitch <= cup.height / 2 - radius:  # the top layer stays below the rim
        local += [(x, y, floor + layer * pitch, 1.0) for x, y in ring]
        layer += 1
    if not local:
        return np.zeros((0, 3))
    return (np.asarray(pose) @ np.array(local).T).T[:, :3]


def containers(task: TaskObjects, scene: SceneSpec, names: list[str] | None = None) -> list[str]:
    """The scene's bodies that hold liquid (the task's cups and bowls), in scene order."""
    return [
        b.name
        for b in scene.bodies
        if isinstance(task.object(b.name), CupObject) and (names is None or b.name in names)
    ]


def holding(
    task: TaskObjects, scene: SceneSpec, poses: Poses, container: str, particles: np.ndarray
) -> np.ndarray:
    """(n,) which particle centres ``container`` holds in these poses."""
    particles = np.asarray(particles, dtype=np.float64).reshape(-1, 3)
    cup, spec = task.object(container), body_spec(scene, container)
    position, orientation = pose_in(scene, poses, container)
    local = (particles - position) @ quat_to_matrix(orientation)
    if cup is None:
        return np.zeros(len(particles), dtype=bool)
    return np.array([cup.holds(spec, p) for p in local], dtype=bool)


def shares(task: TaskObjects, scene: SceneSpec, poses: Poses, particles: np.ndarray) -> dict[str, float]:
    """Each container's share of the liquid (0 when the scene has none)."""
    particles = np.asarray(particles, dtype=np.float64).reshape(-1, 3)
    if not len(particles):
        return {}
    return {
        name: float(holding(task, scene, poses, name, particles).sum()) / len(particles)
        for name in containers(task, scene)
    }


def free_lattice(
    task: TaskObjects, scene: SceneSpec, poses: Poses, container: str, particles: np.ndarray, radius: float
) -> np.ndarray:
    """The container's lattice points no particle occupies, lowest layer first (where poured liquid would go)."""
    cup = task.object(container)
    if not isinstance(cup, CupObject):
        return np.zeros((0, 3))
    position, orientation = pose_in(scene, poses, container)
    return unoccupied(cavity_lattice(cup, radius, pose_matrix(position, orientation)), particles, radius)


def unoccupied(points: np.ndarray, particles: np.ndarray, radius: float) -> np.ndarray:
    """The points (n, 3) no particle of ``radius`` among ``particles`` (m, 3) overlaps, in their order."""
    particles = np.asarray(particles, dtype=np.float64).reshape(-1, 3)
    if not len(particles) or not len(points):
        return points
    gaps = np.linalg.norm(points[:, None, :] - particles[None, :, :], axis=2).min(axis=1)
    return points[gaps >= 2 * radius]


def table_ring(
    task: TaskObjects, scene: SceneSpec, poses: Poses, container: str, count: int, radius: float
) -> np.ndarray:
    """(count, 3) places on the table just outside ``container``'s wall for particles spilled beside it: rings of
    particles resting on the table, ``SPILL_GAP`` out from the wall and outward from there."""
    cup = task.object(container)
    position, _ = pose_in(scene, poses, container)
    outer = cup.outer_radius if isinstance(cup, CupObject) else 0.05
    pitch = 2 * radius + LATTICE_GAP
    points: list[tuple[float, float, float]] = []
    ring = 0
    while len(points) < count:
        r = outer + SPILL_GAP + ring * pitch
        slots = max(1, int(2 * math.pi * r // pitch))
        for k in range(min(slots, count - len(points))):
            angle = 2 * math.pi * k / slots
            points.append(
                (
                    position[0] + r * math.cos(angle),
                    position[1] + r * math.sin(angle),
                    cell.TABLE_HEIGHT + radius,
                )
            )
        ring += 1
    return np.array(points).reshape(-1, 3)
