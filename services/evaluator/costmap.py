"""The oracle's cost to go: how far the TCP still has to travel to the stage goal around what is in the way.

Privileged: it reads the true poses and shapes of every body. Only the oracle evaluator uses it.

The scene is seen in 2.5-D, as a gripper coming from above meets it: every body the tool must not touch is a column
from the table up to its top (a maze wall, a drawer's walls, a bin's rim, a board around its slots). The tool is a
set of vertical prisms hanging from the TCP: the two finger pads, the palm, and the held body at its grasp. On a
1 cm grid over the sampling box, the *floor* F(x, y) is the lowest TCP height at which no tool prism overlaps any
column (the Minkowski sum of their footprints, exact for convex footprints up to the grid's sampling). A held body
with a lift limit (``max_lift``: a turtle kept below the maze's wall tops) adds a *ceiling* on the TCP height.

A path's length is measured as the oracle's approach funnel measures distance: horizontal length plus vertical
travel. A path whose highest floor is h needs at least 2·max(h, z_p, z_g) − z_p − z_g of vertical travel (up over
the highest obstacle, down to the goal), so the cost to go from p is

    min over floor levels h ≤ ceiling of  D_h(p) + 2·max(h, z_p, z_g) − z_p − z_g,

with D_h the 2-D geodesic distance to the goal through the cells whose floor is at most h: going *over* a drawer's
wall (a high level, a short path) and going *around* a maze wall (a low level under the lift ceiling, a long path)
are both candidates, and the cheaper one counts. With nothing in the way this is exactly the horizontal plus
vertical distance. Geodesics are computed lazily, only for the levels a query could still improve on, by
relaxation over a 16-neighbour grid (metric error under 3 %); where the straight line is free the exact distance
is used.
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from shared.geometry import pose_matrix
from shared.messages import BodySpec, SceneSpec, TwinState
from shared.sim import cell, ur5e
from shared.sim.shapes import solid_parts

CELL = 0.01  # grid spacing, metres
LEVEL_STEP = 0.002  # floor heights are grouped to this resolution (metres)
FREE_SLACK = 0.003  # a TCP this far below the floor still counts as free (contact slop, grid sampling)
UNREACHABLE = 1.0  # metres added to the straight-line cost where no free path exists
PALM = (ur5e.PALM_DEPTH, ur5e.TCP_OFFSET)  # the palm spans these depths above the TCP (flange .. palm bottom)
FIELD_CACHE_SIZE = 32  # geodesic fields kept across steps (a stage's fields repeat while nothing moves)
_FIELDS: OrderedDict[bytes, np.ndarray] = OrderedDict()
_FIELDS_LOCK = threading.Lock()
_NEIGHBOURS = [
    (di, dj, math.hypot(di, dj))
    for di in range(-2, 3)
    for dj in range(-2, 3)
    if (di, dj) != (0, 0) and math.gcd(abs(di), abs(dj)) == 1
]


@dataclass(frozen=True)
class Prism:
    """A vertical prism: a convex footprint (counter-clockwise xy polygon) between two heights."""

    polygon: np.ndarray  # (k, 2)
    bottom: float
    top: float


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull of 2-D points (monotone chain)."""
    pts = sorted({(round(x, 9), round(y, 9)) for x, y in np.asarray(points, dtype=np.float64).tolist()})
    if len(pts) < 3:
        return np.array(pts)
    # The cross product of (a - o) and (b - o) written out: a function call per turn was most of a hull's time.
    lower: list[tuple[float, float]] = []
    upper: list[tuple[float, float]] = []
    for chain, order in ((lower, pts), (upper, pts[::-1])):
        for p in order:
            while len(chain) >= 2:
                (ox, oy), (ax, ay) = chain[-2], chain[-1]
                if not (ax - ox) * (p[1] - oy) - (ay - oy) * (p[0] - ox) <= 0:
                    break
                chain.pop()
            chain.append(p)
    return np.array(lower[:-1] + upper[:-1])


def _primitive_points(shape: str, size: list[float]) -> np.ndarray:
    """Points whose convex hull is the primitive (a cylinder or sphere as a 16-gon prism), in its own frame."""
    if shape == "box":
        half = np.asarray(size) / 2
        return np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    angles = np.linspace(0.0, 2 * math.pi, 16, endpoint=False)
    radius = size[0] / math.cos(math.pi / 16)  # the polygon around the circle, not inside it
    height = size[1] / 2 if shape == "cylinder" else size[0]
    ring = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
    return np.concatenate([np.c_[ring, np.full(16, -height)], np.c_[ring, np.full(16, height)]])


def prism(points: np.ndarray) -> Prism:
    return Prism(convex_hull(points[:, :2]), float(points[:, 2].min()), float(points[:, 2].max()))


_PRISMS: OrderedDict[tuple[int, bytes], tuple[BodySpec, list[Prism]]] = OrderedDict()
_PRISMS_LOCK = threading.Lock()
PRISM_CACHE_SIZE = (
    512  # bodies at a pose: a step's scene, and the fixtures and resting bodies of the next steps
)


def body_prisms(body: BodySpec, position: np.ndarray, orientation: np.ndarray) -> list[Prism]:
    """The body as prisms in the world: one per colliding primitive (a mesh by its bounding box).

    Remembered per body and pose: a body that has not moved since the last step (every fixture, most bodies) has
    the same prisms, and their hulls are much of the oracle's time. The key is the body's identity, the body kept
    beside its entry so that no other object can take its id; the prisms are read-only."""
    pose = np.concatenate([np.asarray(position, dtype=np.float64), np.asarray(orientation, dtype=np.float64)])
    key = (id(body), pose.tobytes())
    with _PRISMS_LOCK:
        entry = _PRISMS.get(key)
        if entry is not None and entry[0] is body:
            _PRISMS.move_to_end(key)
            return list(entry[1])
    prisms = _body_prisms(body, position, orientation)
    for piece in prisms:
        piece.polygon.setflags(write=False)
    with _PRISMS_LOCK:
        _PRISMS[key] = (body, prisms)
        while len(_PRISMS) > PRISM_CACHE_SIZE:
            _PRISMS.popitem(last=False)
    return list(prisms)


def _body_prisms(body: BodySpec, position: np.ndarray, orientation: np.ndarray) -> list[Prism]:
    frame = pose_matrix(position, orientation)
    if body.shape == "compound":
        pieces = [
            (part.shape, part.size, frame @ pose_matrix(part.pose.position, part.pose.orientation))
            for part in solid_parts(body)
        ]
    else:
        shape = "box" if body.shape == "mesh" else body.shape
        pieces = [(shape, body.size, frame)]
    out = []
    for shape, size, where in pieces:
        local = _primitive_points(shape, size)
        out.append(prism(local @ where[:3, :3].T + where[:3, 3]))
    return out


def held_prism(body: BodySpec, position: np.ndarray, orientation: np.ndarray) -> Prism:
    """A held body as one prism, the hull of its parts: what it carries in a cavity does not matter for where it
    may go, and one prism instead of a cup's sixteen wall pieces keeps the floor map cheap."""
    parts = body_prisms(body, position, orientation)
    return Prism(
        convex_hull(np.concatenate([p.polygon for p in parts])),
        min(p.bottom for p in parts),
        max(p.top for p in parts),
    )


def tool_prisms(state: TwinState) -> list[Prism]:
    """The finger pads and the palm at the state's TCP pose and jaw opening, in the world."""
    return gripper_prisms(np.array(state.tcp.position), np.array(state.tcp.orientation), state.opening)


def gripper_prisms(
    position: np.ndarray, orientation: np.ndarray, opening: float, palm: bool = True
) -> list[Prism]:
    """The two finger pads, then the palm (unless ``palm`` is false: the pads' checks, many per step, need only
    them), for the TCP at ``position``/``orientation`` and a jaw ``opening``."""
    tcp = pose_matrix(position, orientation)
    half, thick = opening / 2, ur5e.FINGER_THICKNESS
    pad_depth = ur5e.FINGERTIP_BELOW_TCP
    palm_low = (
        ur5e.PALM_DEPTH - ur5e.TCP_OFFSET
    )  # TCP frame z: the tool's z points from the flange to the pads
    boxes = [
        ((0.022, thick, pad_depth - palm_low), (0.0, sign * (half + thick / 2), (pad_depth + palm_low) / 2))
        for sign in (1.0, -1.0)
    ]
    if palm:
        boxes.append(((0.05, 0.11, ur5e.PALM_DEPTH), (0.0, 0.0, palm_low - ur5e.PALM_DEPTH / 2)))
    out = []
    for size, centre in boxes:
        local = _primitive_points("box", list(size)) + np.asarray(centre)
        out.append(prism(local @ tcp[:3, :3].T + tcp[:3, 3]))
    return out


def _normals(polygon: np.ndarray) -> np.ndarray:
    edges = np.roll(polygon, -1, axis=0) - polygon
    return np.stack([edges[:, 1], -edges[:, 0]], axis=1)


def pads_clear(pads: list[Prism], body: list[Prism], slack: float = FREE_SLACK) -> bool:
    """Whether no finger pad rests on or in ``body``: each pad's bottom above every part its footprint overlaps."""
    for pad in pads:
        lo, hi = pad.polygon.min(axis=0), pad.polygon.max(axis=0)
        for part in body:
            if part.top <= pad.bottom + slack:
                continue
            if np.any(part.polygon.max(axis=0) < lo) or np.any(part.polygon.min(axis=0) > hi):
                continue  # their bounding boxes do not meet
            if _overlapping(part.polygon, pad.polygon, np.zeros((1, 2)))[0]:
                return False
    return True


def _overlapping(obstacle: np.ndarray, tool: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """For each offset (n, 2): whether ``tool`` moved by it overlaps ``obstacle`` (convex polygons; separating
    axis test over both polygons' edge normals, all normals at once)."""
    normals = np.concatenate([_normals(obstacle), _normals(tool)]).T  # (2, k)
    o, t, shift = obstacle @ normals, tool @ normals, offsets @ normals
    return np.all((t.max(axis=0) + shift >= o.min(axis=0)) & (t.min(axis=0) + shift <= o.max(axis=0)), axis=1)


@dataclass
class CostToGo:
    """Cost to go to ``goal`` for the tool of ``state`` among ``obstacles`` (see the module docstring).

    ``ceiling``: the highest TCP the held body's lift limit allows (None: no limit). Queries are cheap; the floor
    map is built once, geodesics per level on first use.
    """

    obstacles: list[Prism]
    tool: list[Prism]  # in the world, at the state's TCP
    tcp: np.ndarray
    goal: np.ndarray
    ceiling: float | None = None
    box_min: tuple[float, float] = (-0.50, -0.28)
    box_max: tuple[float, float] = (0.50, 0.28)
    floor: np.ndarray = field(init=False)
    levels: np.ndarray = field(init=False)
    _fields: dict[int, np.ndarray] = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        self.xs, self.ys, grid = _grid(self.box_min, self.box_max)
        depth = max(float(self.tcp[2] - t.bottom) for t in self.tool)
        floor = np.full(len(grid), cell.TABLE_HEIGHT + depth)
        _raise_floor(floor, self.xs, self.ys, grid, self.obstacles, self.tool, self.tcp)
        self.floor = floor.reshape(len(self.xs), len(self.ys))
        levels = np.unique(np.ceil(self.floor / LEVEL_STEP) * LEVEL_STEP)
        if self.ceiling is not None:
            levels = levels[levels <= self.ceiling + FREE_SLACK]
        self.levels = levels
        self.goal_cell = self._cell(self.goal)

    # --------------------------------------------------------------------------------------------- grid
    def _cell(self, point: np.ndarray) -> tuple[int, int]:
        i = int(np.clip(round((point[0] - self.box_min[0]) / CELL), 0, len(self.xs) - 1))
        j = int(np.clip(round((point[1] - self.box_min[1]) / CELL), 0, len(self.ys) - 1))
        return i, j

    def floor_at(self, point: np.ndarray) -> float:
        return float(self.floor[self._cell(point)])

    def _inside(self, point: np.ndarray) -> bool:
        """Whether the tool at ``point`` overlaps something, even allowing for the grid's sampling (a neighbour)."""
        i0, j0 = self._cell(point)
        if (i0, j0) == self.goal_cell:
            return False
        around = self.floor[max(i0 - 1, 0) : i0 + 2, max(j0 - 1, 0) : j0 + 2]
        return float(point[2]) < float(around.min()) - FREE_SLACK

    def _geodesic(self, level_index: int) -> np.ndarray:
        """2-D geodesic distance to the goal's cell through the cells whose floor is at most the level."""
        if level_index in self._fields:
            return self._fields[level_index]
        free = self.floor <= self.levels[level_index] + FREE_SLACK
        # The field depends only on the free cells and the goal's cell: the tool's shape travels with the TCP, so
        # while nothing else moves (a whole navigate stage) every step's field is the same.
        key = hashlib.sha256(np.packbits(free).tobytes() + repr(self.goal_cell).encode()).digest()
        with _FIELDS_LOCK:
            if key in _FIELDS:
                _FIELDS.move_to_end(key)
                self._fields[level_index] = _FIELDS[key]
                return _FIELDS[key]
        free[self.goal_cell] = True  # the last approach onto the goal is the funnel's business
        blocked = np.where(free, 0.0, np.inf)
        distance = np.full(free.shape, np.inf)
        distance[self.goal_cell] = 0.0
        nx, ny = free.shape
        moves = []
        for di, dj, length in _NEIGHBOURS:
            # distance[i, j] <- distance[i - di, j - dj] + length (+ inf where [i, j] is blocked)
            target = (slice(max(di, 0), nx + min(di, 0)), slice(max(dj, 0), ny + min(dj, 0)))
            source = (slice(max(-di, 0), nx + min(-di, 0)), slice(max(-dj, 0), ny + min(-dj, 0)))
            moves.append((target, source, blocked[target] + length * CELL))
        for _ in range(4 * (nx + ny)):
            before = distance.copy()
            for target, source, step in moves:  # in place: a wave travels several cells per sweep
                view = distance[target]
                np.minimum(view, distance[source] + step, out=view)
            if np.array_equal(before, distance):
                break
        distance.setflags(write=False)
        with _FIELDS_LOCK:
            _FIELDS[key] = distance
            while len(_FIELDS) > FIELD_CACHE_SIZE:
                _FIELDS.popitem(last=False)
        self._fields[level_index] = distance
        return distance

    def _straight_free(self, point: np.ndarray, level: float) -> bool:
        """Whether the straight line to the goal stays at or below ``level`` (the goal's own cell aside), sampled
        every half cell. All samples at once: the oracle asks this for every candidate of every view (a fifth of
        its time one sample at a time); each sample's cell is what ``_cell`` gives it (``rint`` rounds half to
        even, as ``round`` does), so the answer is the same."""
        steps = max(2, int(np.linalg.norm(point[:2] - self.goal[:2]) / (CELL / 2)) + 1)
        samples = point + np.linspace(0.0, 1.0, steps)[:, None] * (self.goal - point)
        i = np.clip(np.rint((samples[:, 0] - self.box_min[0]) / CELL), 0, len(self.xs) - 1).astype(np.intp)
        j = np.clip(np.rint((samples[:, 1] - self.box_min[1]) / CELL), 0, len(self.ys) - 1).astype(np.intp)
        above = self.floor[i, j] > level + FREE_SLACK
        goal = (i == self.goal_cell[0]) & (j == self.goal_cell[1])
        return not bool((above & ~goal).any())

    def _planar(self, level_index: int, point: np.ndarray) -> float:
        """D_h(point): exact where the straight line is free, else through the grid from a neighbouring cell."""
        if self._straight_free(point, float(self.levels[level_index])):
            return float(np.linalg.norm(point[:2] - self.goal[:2]))
        distance = self._geodesic(level_index)
        i0, j0 = self._cell(point)
        best = np.inf
        # The point's own cell, or where the grid's sampling blocks it, a neighbour.
        for i in range(max(i0 - 1, 0), min(i0 + 2, distance.shape[0])):
            for j in range(max(j0 - 1, 0), min(j0 + 2, distance.shape[1])):
                if np.isfinite(distance[i, j]):
                    centre = np.array([self.xs[i], self.ys[j]])
                    best = min(best, distance[i, j] + float(np.linalg.norm(point[:2] - centre)))
        return best

    # -------------------------------------------------------------------------------------------- query
    def cost(self, point: np.ndarray, goal_z: float | None = None) -> float:
        """Horizontal plus vertical length of the shortest free path from ``point`` to the goal (metres); with
        ``goal_z`` the goal's height is taken as that (where in a band of goal heights the path would end)."""
        point = np.asarray(point, dtype=np.float64)
        zp = float(point[2])
        zg = float(self.goal[2]) if goal_z is None else float(goal_z)
        h0 = max(zp, zg)
        horizontal = float(np.linalg.norm(point[:2] - self.goal[:2]))
        straight = horizontal + abs(zp - zg)
        if self.ceiling is not None and zp > self.ceiling + FREE_SLACK:
            return straight + UNREACHABLE
        if self._inside(point):
            return straight + UNREACHABLE  # the tool would be in something here: no free path starts from it
        # The lowest usable level is the highest floor level at or below max(z_p, z_g); above it, each level
        # opens more of the grid at the price of climbing to it.
        below = np.flatnonzero(self.levels <= h0 + FREE_SLACK)
        start = int(below[-1]) if len(below) else 0
        best = np.inf
        for index in range(start, len(self.levels)):
            height = max(float(self.levels[index]), h0)
            climb = 2.0 * height - zp - zg
            if horizontal + climb >= best:
                break  # levels only rise: no later level can be cheaper
            best = min(best, self._planar(index, point) + climb)
        return best if np.isfinite(best) else straight + UNREACHABLE


def _grid(
    box_min: tuple[float, float], box_max: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xs = np.arange(box_min[0], box_max[0] + CELL / 2, CELL)
    ys = np.arange(box_min[1], box_max[1] + CELL / 2, CELL)
    return xs, ys, np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)


def _raise_floor(
    floor: np.ndarray,
    xs: np.ndarray,
    ys: np.ndarray,
    grid: np.ndarray,
    obstacles: list[Prism],
    tool: list[Prism],
    tcp: np.ndarray,
) -> None:
    """Raise ``floor`` (one TCP height per point of the grid ``xs`` x ``ys``) wherever a tool prism would overlap
    an obstacle prism."""
    for part in tool:
        # The tool part's footprint relative to the TCP, and how far its bottom hangs below the TCP.
        footprint, below = part.polygon - tcp[:2], float(tcp[2] - part.bottom)
        reach_lo, reach_hi = footprint.min(axis=0), footprint.max(axis=0)
        for obstacle in obstacles:
            if obstacle.top + below <= cell.TABLE_HEIGHT:
                continue  # never above the table's own floor for this part (the palm over low things)
            lo, hi = obstacle.polygon.min(axis=0) - reach_hi, obstacle.polygon.max(axis=0) - reach_lo
            # The grid points inside [lo, hi], found on the sorted axes: the same points, in the same order, as
            # testing every point of the grid (a fifth of the oracle's time when it did).
            i0, i1 = np.searchsorted(xs, lo[0], "left"), np.searchsorted(xs, hi[0], "right")
            j0, j1 = np.searchsorted(ys, lo[1], "left"), np.searchsorted(ys, hi[1], "right")
            if i0 >= i1 or j0 >= j1:
                continue
            near = (np.arange(i0, i1)[:, None] * len(ys) + np.arange(j0, j1)[None, :]).ravel()
            hits = near[_overlapping(obstacle.polygon, footprint, grid[near])]
            floor[hits] = np.maximum(floor[hits], obstacle.top + below)


def inflated(tool: list[Prism], margin: float) -> list[Prism]:
    """The tool's prisms grown by ``margin`` on every side of their footprint (a square's corners: conservative)."""
    corners = np.array([[dx, dy] for dx in (-margin, margin) for dy in (-margin, margin)])
    return [
        Prism(convex_hull((t.polygon[:, None, :] + corners[None, :, :]).reshape(-1, 2)), t.bottom, t.top)
        for t in tool
    ]


@dataclass
class ToolClearance:
    """Per body, how high the TCP must be for the tool, grown by ``margin``, to pass over it (−inf: never under it).

    The oracle's safety uses it: how close the gripper's pads and what it holds come to each body along a path,
    with a margin for what the world may differ by (a few millimetres of pose error).
    """

    bodies: dict[str, list[Prism]]
    tool: list[Prism]
    tcp: np.ndarray
    margin: float
    box_min: tuple[float, float] = (-0.50, -0.28)
    box_max: tuple[float, float] = (0.50, 0.28)

    def __post_init__(self) -> None:
        self.xs, self.ys, grid = _grid(self.box_min, self.box_max)
        grown = inflated(self.tool, self.margin)
        self.floors: dict[str, np.ndarray] = {}
        for name, prisms in self.bodies.items():
            floor = np.full(len(grid), -np.inf)
            _raise_floor(floor, self.xs, self.ys, grid, prisms, grown, self.tcp)
            self.floors[name] = floor.reshape(len(self.xs), len(self.ys))

    def clearance(self, name: str, points: np.ndarray) -> np.ndarray:
        """Height of the TCP above what ``name`` requires at each point (inf where the tool never overlaps it)."""
        i = np.clip(np.round((points[:, 0] - self.box_min[0]) / CELL).astype(int), 0, len(self.xs) - 1)
        j = np.clip(np.round((points[:, 1] - self.box_min[1]) / CELL).astype(int), 0, len(self.ys) - 1)
        return points[:, 2] - self.floors[name][i, j]


def turned_freely(tool: list[Prism], axis: np.ndarray, sides: int = 16) -> list[Prism]:
    """The part of the tool that stays where it is whatever the tool's yaw about the vertical through ``axis``: per
    prism the disc about the axis inside its footprint (a polygon of ``sides``), none for a prism off the axis (the
    finger pads). A stage that turns what the tool holds (an align relation) passes a gap its width fits, whichever
    way the tool points now."""
    out = []
    for piece in tool:
        polygon = piece.polygon
        edges = np.roll(polygon, -1, axis=0) - polygon
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        # Counter-clockwise polygon: the outward normal is (dy, -dx); the axis is inside when every edge is ahead.
        depth = ((polygon - axis[:2]) * normals).sum(axis=1)
        radius = float(depth.min())
        if radius <= 0:
            continue
        angles = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
        disc = axis[:2] + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        out.append(Prism(disc, piece.bottom, piece.top))
    return out


def scene_cost(
    scene: SceneSpec,
    state: TwinState,
    goal: np.ndarray,
    held: str | None,
    ceiling: float | None,
    box_min: tuple[float, float] = (-0.50, -0.28),
    box_max: tuple[float, float] = (0.50, 0.28),
    turnable: bool = False,
) -> CostToGo:
    """The cost to go for ``state``'s tool (and ``held`` body at its current pose) among every other body.

    ``turnable``: the stage turns the held body about the vertical as it goes (``turned_freely``)."""
    poses = {b.name: (np.array(b.position), np.array(b.orientation)) for b in state.bodies}
    obstacles: list[Prism] = []
    tool = tool_prisms(state)
    for body in scene.bodies:
        if body.name == "table":
            continue  # the floor map starts at the table top
        position, orientation = poses.get(
            body.name, (np.array(body.pose.position), np.array(body.pose.orientation))
        )
        if body.name == held:
            tool.append(held_prism(body, position, orientation))
        else:
            obstacles.extend(body_prisms(body, position, orientation))
    if turnable:
        tool = turned_freely(tool, np.array(state.tcp.position))
    return CostToGo(
        obstacles, tool, np.array(state.tcp.position), np.asarray(goal), ceiling, box_min, box_max
    )


def scene_clearance(
    scene: SceneSpec, state: TwinState, names: list[str], held: str | None, margin: float
) -> ToolClearance:
    """``ToolClearance`` of ``state``'s tool (with ``held`` at its current pose) for the bodies ``names``."""
    poses = {b.name: (np.array(b.position), np.array(b.orientation)) for b in state.bodies}
    tool = tool_prisms(state)
    bodies: dict[str, list[Prism]] = {}
    for body in scene.bodies:
        position, orientation = poses.get(
            body.name, (np.array(body.pose.position), np.array(body.pose.orientation))
        )
        if body.name == held:
            tool.append(held_prism(body, position, orientation))
        elif body.name in names:
            bodies[body.name] = body_prisms(body, position, orientation)
    return ToolClearance(bodies, tool, np.array(state.tcp.position), margin)
