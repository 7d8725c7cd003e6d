"""Parametric task objects built from primitives: rings, cups, bowls, bins, a slotted board, maze walls, a drawer.

PyBullet has no hollow primitives, so hollow and concave objects are compounds of boxes and cylinders (every
simulator user rebuilds them from the same ``PartSpec`` list, and the grasp rule and the oracle measure the same
parts). Round walls are N boxes on a regular polygon whose faces touch the circle of the outer radius, so a ring
or a cup has no gaps (particles stay in a cup) and a flat top (rings stack). Every compound's frame is the centre of
its solid envelope: a cylinder (radius, height) for round things, a box for the others.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from shared.geometry import quat_from_yaw
from shared.messages import PartSpec, Pose

Color = tuple[float, float, float, float]


def _part(
    shape: str, size: list[float], xyz: tuple[float, float, float], yaw: float = 0.0, **extra: object
) -> PartSpec:
    return PartSpec(
        shape=shape,  # type: ignore[arg-type]
        size=[float(s) for s in size],
        pose=Pose(position=tuple(float(v) for v in xyz), orientation=tuple(quat_from_yaw(yaw))),
        **extra,  # type: ignore[arg-type]
    )


def round_wall(
    outer_radius: float, thickness: float, height: float, z: float, segments: int
) -> list[PartSpec]:
    """A closed round wall of ``segments`` boxes, outer faces on the circle of ``outer_radius``, centred at ``z``."""
    if not 0 < thickness < outer_radius:
        raise ValueError("wall thickness must be between 0 and the outer radius")
    if segments < 6:
        raise ValueError("a round wall needs at least 6 segments")
    half_angle = math.pi / segments
    length = 2 * outer_radius * math.tan(half_angle)  # the outer faces meet at the polygon's corners
    middle = outer_radius - thickness / 2
    parts = []
    for k in range(segments):
        angle = 2 * half_angle * k
        parts.append(
            _part(
                "box",
                [thickness, length, height],
                (middle * math.cos(angle), middle * math.sin(angle), z),
                angle,
            )
        )
    return parts


def ring(
    outer_radius: float, inner_radius: float, height: float, segments: int = 16, collision_segments: int = 8
) -> list[PartSpec]:
    """A tape roll: a round wall from ``inner_radius`` to ``outer_radius``.

    It collides as a coarser polygon than it is drawn: contact cost grows with the boxes touching (every box on
    the table or on another roll is a manifold of up to four points), and stacking only needs flat faces. The
    collision polygon's corners lie on the outer circle, so nothing of it reaches past the drawn roll and a jaw
    around the roll keeps its full clearance.
    """
    if not 0 < inner_radius < outer_radius:
        raise ValueError("a ring needs 0 < inner_radius < outer_radius")
    thickness = outer_radius - inner_radius
    drawn = [
        p.model_copy(update={"role": "visual"})
        for p in round_wall(outer_radius, thickness, height, 0.0, segments)
    ]
    apothem = outer_radius * math.cos(math.pi / collision_segments)
    if apothem <= inner_radius:
        raise ValueError(
            "the collision polygon leaves no wall: use more collision_segments or a thicker ring"
        )
    solid = round_wall(apothem, apothem - inner_radius, height, 0.0, collision_segments)
    return drawn + [p.model_copy(update={"role": "collision"}) for p in solid]


def cup(outer_radius: float, height: float, wall: float, bottom: float, segments: int = 12) -> list[PartSpec]:
    """An open cup (or a bowl): a disc bottom and a round wall on it; open at the top."""
    if not 0 < bottom < height:
        raise ValueError("a cup's bottom must be thinner than its height")
    parts = [_part("cylinder", [outer_radius, bottom], (0.0, 0.0, -height / 2 + bottom / 2))]
    return parts + round_wall(outer_radius, wall, height - bottom, bottom / 2, segments)


def cup_inner_radius(outer_radius: float, wall: float) -> float:
    return outer_radius - wall


def open_box(size: tuple[float, float, float], wall: float, bottom: float) -> list[PartSpec]:
    """A bin: a floor and four walls, open at the top."""
    sx, sy, sz = size
    if not (0 < 2 * wall < min(sx, sy) and 0 < bottom < sz):
        raise ValueError("bin walls must be thinner than half the bin, its floor thinner than its height")
    wall_height = sz - bottom
    z = -sz / 2 + bottom + wall_height / 2
    return [
        _part("box", [sx, sy, bottom], (0.0, 0.0, -sz / 2 + bottom / 2)),
        _part("box", [wall, sy, wall_height], (-sx / 2 + wall / 2, 0.0, z)),
        _part("box", [wall, sy, wall_height], (sx / 2 - wall / 2, 0.0, z)),
        _part("box", [sx - 2 * wall, wall, wall_height], (0.0, -sy / 2 + wall / 2, z)),
        _part("box", [sx - 2 * wall, wall, wall_height], (0.0, sy / 2 - wall / 2, z)),
    ]


@dataclass(frozen=True)
class Slot:
    """An axis-aligned rectangular hole through a board (board frame)."""

    x: float
    y: float
    width: float  # along x
    depth: float  # along y


def slotted_board(size: tuple[float, float, float], slots: list[Slot]) -> list[PartSpec]:
    """A plate with rectangular through-holes, as the boxes of the grid cut by the holes' edges (merged along x)."""
    sx, sy, sz = size
    xs = sorted({-sx / 2, sx / 2, *(s.x - s.width / 2 for s in slots), *(s.x + s.width / 2 for s in slots)})
    ys = sorted({-sy / 2, sy / 2, *(s.y - s.depth / 2 for s in slots), *(s.y + s.depth / 2 for s in slots)})
    for s in slots:
        if not (-sx / 2 < s.x - s.width / 2 and s.x + s.width / 2 < sx / 2):
            raise ValueError("a slot must lie inside the board")
        if not (-sy / 2 < s.y - s.depth / 2 and s.y + s.depth / 2 < sy / 2):
            raise ValueError("a slot must lie inside the board")

    def in_slot(x: float, y: float) -> bool:
        return any(abs(x - s.x) < s.width / 2 and abs(y - s.y) < s.depth / 2 for s in slots)

    parts: list[PartSpec] = []
    for y0, y1 in itertools.pairwise(ys):
        run: float | None = None
        for i, (x0, x1) in enumerate(itertools.pairwise(xs)):
            solid = not in_slot((x0 + x1) / 2, (y0 + y1) / 2)
            if solid and run is None:
                run = x0
            end = i == len(xs) - 2
            if run is not None and (not solid or end):
                stop = x1 if solid else x0
                parts.append(_part("box", [stop - run, y1 - y0, sz], ((run + stop) / 2, (y0 + y1) / 2, 0.0)))
                run = None
    return parts


def walls(
    segments: list[tuple[float, float, float, float]], thickness: float, height: float
) -> list[PartSpec]:
    """Straight walls from (x0, y0) to (x1, y1), standing on the body's bottom (frame centre at half ``height``)."""
    parts = []
    for x0, y0, x1, y1 in segments:
        length = math.hypot(x1 - x0, y1 - y0)
        if length <= 0:
            raise ValueError("a wall needs two different end points")
        yaw = math.atan2(y1 - y0, x1 - x0)
        parts.append(
            _part("box", [length + thickness, thickness, height], ((x0 + x1) / 2, (y0 + y1) / 2, 0.0), yaw)
        )
    return parts


@dataclass(frozen=True)
class DrawerGeometry:
    """A cabinet with one drawer that slides out of its front (local -x) on a prismatic joint.

    Cabinet frame: centre of its outer box; the front opening faces -x. The drawer's link frame is the centre of
    the drawer's box (without knob); at joint position 0 it sits fully inside. Opening the drawer moves it along
    -x, so the joint axis is (-1, 0, 0) and the position is the opening in metres.
    """

    cabinet: tuple[float, float, float]  # outer extents
    wall: float
    drawer_height: float
    clearance: float = 0.003
    knob: tuple[float, float, float] = (0.025, 0.04, 0.03)  # extents (x out of the front, y along it, z)
    knob_standoff: float = 0.04  # from the front panel to the knob's centre

    @property
    def drawer(self) -> tuple[float, float, float]:
        sx, sy, _ = self.cabinet
        return (sx - self.wall - self.clearance, sy - 2 * self.wall - 2 * self.clearance, self.drawer_height)

    def drawer_origin(self) -> tuple[float, float, float]:
        """The drawer's centre in the cabinet frame when closed."""
        sx, _, sz = self.cabinet
        dx, _, dz = self.drawer
        return (-sx / 2 + dx / 2, 0.0, -sz / 2 + self.wall + self.clearance + dz / 2)

    def cabinet_parts(self) -> list[PartSpec]:
        sx, sy, sz = self.cabinet
        w = self.wall
        side_height = sz - 2 * w
        return [
            _part("box", [sx, sy, w], (0.0, 0.0, -sz / 2 + w / 2)),  # floor
            _part("box", [sx, sy, w], (0.0, 0.0, sz / 2 - w / 2)),  # top
            _part("box", [w, sy, side_height], (sx / 2 - w / 2, 0.0, 0.0)),  # back
            _part("box", [sx - w, w, side_height], (-w / 2, -sy / 2 + w / 2, 0.0)),  # sides
            _part("box", [sx - w, w, side_height], (-w / 2, sy / 2 - w / 2, 0.0)),
        ]

    def drawer_parts(self) -> list[PartSpec]:
        dx, dy, dz = self.drawer
        w = self.wall
        kx, ky, kz = self.knob
        inner_height = dz - w
        z = -dz / 2 + w + inner_height / 2
        post = (self.knob_standoff - kx / 2, 0.016, 0.014)
        return [
            _part("box", [dx, dy, w], (0.0, 0.0, -dz / 2 + w / 2), grip=False),  # floor
            _part("box", [w, dy, inner_height], (-dx / 2 + w / 2, 0.0, z), grip=False),  # front panel
            _part("box", [w, dy, inner_height], (dx / 2 - w / 2, 0.0, z), grip=False),  # back
            _part("box", [dx - 2 * w, w, inner_height], (0.0, -dy / 2 + w / 2, z), grip=False),
            _part("box", [dx - 2 * w, w, inner_height], (0.0, dy / 2 - w / 2, z), grip=False),
            _part("box", list(post), (-dx / 2 - post[0] / 2, 0.0, z), grip=False),
            _part(
                "box", [kx, ky, kz], (-dx / 2 - self.knob_standoff, 0.0, z)
            ),  # the knob: what a jaw catches
        ]

    def knob_position(self) -> np.ndarray:
        """The knob's centre in the drawer's link frame."""
        dx, _, dz = self.drawer
        inner_height = dz - self.wall
        return np.array([-dx / 2 - self.knob_standoff, 0.0, -dz / 2 + self.wall + inner_height / 2])

    def floor_top(self) -> float:
        """Height of the drawer's inner floor above the drawer's centre (its frame)."""
        return -self.drawer[2] / 2 + self.wall
