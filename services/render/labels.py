"""Label placement for the visual prompt: candidate ids and Set-of-Mark numbers that never collide.

Every label belongs to an anchor (a candidate's endpoint marker, a body's centre). Labels are placed one at a time,
the most crowded anchor first, at the nearest free spot around their anchor: a spot is free when the label's box
stays inside the frame, intersects no label placed before it and covers no marker (every endpoint marker, the TCP
ring, every Set-of-Mark anchor, its own marker included). Among free spots, one that covers fewer drawn path pixels
wins over a nearer one that hides a path. A label pushed away from its anchor gets a leader line.

A candidate's label is placed outward: its request carries the direction its path arrives in at the anchor and the
path's own pixels. Spots ahead of the path (beyond the endpoint, along that direction) cost less than spots beside or
behind it (``ANGLE_WEIGHT``), and no spot may cover its own line (``OWN_CLEARANCE`` around every pixel of it): a
label never hides the direction it names.

When no spot around the anchor is free, the whole frame is searched; only a frame too small for all labels leaves a
label where it overlaps least, and ``Placement.clear`` says so (the legibility benchmark counts it, it is never
hidden). Placement is deterministic: the same anchors, sizes and ink give the same boxes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from shared.geometry import densify

GAP = 2  # pixels kept between a label's box and any other label or marker
# Distances (pixels, from the anchor's marker edge to the label box) tried in turn; past the first two rings a
# leader line joins the label to its anchor.
RINGS = (3, 10, 20, 32, 46, 62, 82, 106, 136, 172)
DIRECTIONS = 16
LEADER_FROM = 9  # a label whose box is farther than this from its marker's edge gets a leader line
INK_WEIGHT = 60.0  # cost of covering a whole box of path pixels, in pixels of distance
# Cost of a spot opposite the path's direction (behind the endpoint, over its own line), in pixels of distance; a
# spot beside it costs half. A label ahead one ring out beats one behind at the nearest ring.
ANGLE_WEIGHT = 24.0
# Pixels: half the outlined path's width and a pixel; no label box comes this close to its own line.
OWN_CLEARANCE = 5
OWN_SPACING = 2.0  # pixels between the samples of a label's own line


@dataclass(frozen=True)
class Box:
    """A pixel rectangle, ``x0 <= x < x1``, ``y0 <= y < y1``."""

    x0: int
    y0: int
    x1: int
    y1: int

    def intersects(self, other: Box, gap: int = 0) -> bool:
        return not (
            self.x1 + gap <= other.x0
            or other.x1 + gap <= self.x0
            or self.y1 + gap <= other.y0
            or other.y1 + gap <= self.y0
        )

    def touches_circle(self, cx: float, cy: float, radius: float) -> bool:
        nx = min(max(cx, self.x0), self.x1 - 1)
        ny = min(max(cy, self.y0), self.y1 - 1)
        return (nx - cx) ** 2 + (ny - cy) ** 2 < radius**2

    def inside(self, width: int, height: int) -> bool:
        return self.x0 >= 0 and self.y0 >= 0 and self.x1 <= width and self.y1 <= height

    def nearest(self, x: float, y: float) -> tuple[float, float]:
        return min(max(x, self.x0), self.x1 - 1), min(max(y, self.y0), self.y1 - 1)


@dataclass(frozen=True)
class Marker:
    """A round mark drawn on the image (an endpoint, the TCP ring, a mark's anchor dot) that no label may cover."""

    x: float
    y: float
    radius: float


@dataclass(frozen=True)
class LabelRequest:
    key: str  # unique per image: "T3", "mark:2"
    anchor: Marker  # the marker the label names (labels never cover it either)
    width: int
    height: int
    # A candidate's label: the unit direction (image x, y) its path arrives in at the anchor, and the path's own
    # pixels (n, 2), which the label may not cover. None: a mark's label (no direction, no line).
    direction: tuple[float, float] | None = None
    own: np.ndarray | None = field(default=None, compare=False, repr=False)


@dataclass(frozen=True)
class Placement:
    key: str
    box: Box
    anchor: Marker
    leader: bool  # drawn with a leader line from the anchor's edge to the box
    clear: bool  # False only when no free spot existed anywhere in the frame


def _crowding(requests: list[LabelRequest]) -> list[LabelRequest]:
    """Most crowded anchors first: they have the fewest free spots near them."""

    def neighbours(r: LabelRequest) -> int:
        return sum(
            1
            for o in requests
            if o is not r and math.hypot(o.anchor.x - r.anchor.x, o.anchor.y - r.anchor.y) < 60
        )

    return sorted(requests, key=lambda r: (-neighbours(r), r.anchor.y, r.anchor.x, r.key))


_RING = np.repeat(np.array(RINGS, dtype=np.float64), DIRECTIONS)
# Start up-right of the anchor (where a reader looks for a label first), then go round.
_THETA = np.tile(-math.pi / 4 + 2 * math.pi * np.arange(DIRECTIONS) / DIRECTIONS, len(RINGS))
_DX, _DY = np.cos(_THETA), np.sin(_THETA)


def _spots(request: LabelRequest, width: int, height: int) -> np.ndarray:
    """Candidate boxes (n, 5: x0, y0, x1, y1, cost) on rings around the anchor, cheapest first: the ring's
    distance, plus for a candidate's label ``ANGLE_WEIGHT`` times how far the spot turns from its path's direction
    (0 straight ahead, 1 behind)."""
    del width, height  # the frame test is ``_free``'s
    a = request.anchor
    w, h = request.width, request.height
    if request.direction is None:
        dx, dy, turn = _DX, _DY, np.zeros(len(_RING))
    else:
        ahead = math.atan2(request.direction[1], request.direction[0])
        theta = ahead + 2 * math.pi * np.arange(DIRECTIONS) / DIRECTIONS
        theta = np.tile(theta, len(RINGS))
        dx, dy = np.cos(theta), np.sin(theta)
        turn = np.abs((theta - ahead + math.pi) % (2 * math.pi) - math.pi) / math.pi
    d = a.radius + GAP + _RING
    # The box's edge, not its centre, sits about ``d`` from the anchor along the direction.
    cx = a.x + dx * d + np.copysign(w / 2, dx) * np.minimum(1.0, np.abs(dx) * 1.5)
    cy = a.y + dy * d + np.copysign(h / 2, dy) * np.minimum(1.0, np.abs(dy) * 1.5)
    x0 = np.round(cx - w / 2).astype(np.int64)
    y0 = np.round(cy - h / 2).astype(np.int64)
    cost = np.round(_RING + ANGLE_WEIGHT * turn).astype(np.int64)
    order = np.argsort(cost, kind="stable")
    return np.column_stack([x0, y0, x0 + w, y0 + h, cost])[order]


def _off_own_line(spots: np.ndarray, own: np.ndarray | None) -> np.ndarray:
    """Which boxes keep ``OWN_CLEARANCE`` from every pixel of the label's own line (all, without one)."""
    if own is None or len(own) == 0:
        return np.ones(len(spots), dtype=bool)
    c = OWN_CLEARANCE
    x, y = own[:, 0][None, :], own[:, 1][None, :]
    near = (
        (x >= spots[:, 0:1] - c)
        & (x < spots[:, 2:3] + c)
        & (y >= spots[:, 1:2] - c)
        & (y < spots[:, 3:4] + c)
    )
    return ~near.any(axis=1)


def _free(spots: np.ndarray, placed: list[Box], markers: list[Marker], width: int, height: int) -> np.ndarray:
    """Which candidate boxes are inside the frame and clear of every placed box and marker (vectorised)."""
    x0, y0, x1, y1 = (spots[:, k : k + 1] for k in range(4))
    ok = ((x0 >= 0) & (y0 >= 0) & (x1 <= width) & (y1 <= height))[:, 0]
    if placed:
        b = np.array([(p.x0, p.y0, p.x1, p.y1) for p in placed], dtype=np.int64).T
        hit = ~((x1 + GAP <= b[0]) | (b[2] + GAP <= x0) | (y1 + GAP <= b[1]) | (b[3] + GAP <= y0))
        ok &= ~hit.any(axis=1)
    if markers:
        m = np.array([(k.x, k.y, k.radius + GAP) for k in markers]).T
        nx = np.minimum(np.maximum(m[0], x0), x1 - 1)
        ny = np.minimum(np.maximum(m[1], y0), y1 - 1)
        ok &= ((nx - m[0]) ** 2 + (ny - m[1]) ** 2 >= m[2] ** 2).all(axis=1)
    return ok


def _ink_share(spots: np.ndarray, integral: np.ndarray | None, width: int, height: int) -> np.ndarray:
    """Share of each candidate box covered by drawn path pixels (0 without an ink mask)."""
    if integral is None:
        return np.zeros(len(spots))
    x0 = np.clip(spots[:, 0], 0, width)
    y0 = np.clip(spots[:, 1], 0, height)
    x1 = np.clip(spots[:, 2], 0, width)
    y1 = np.clip(spots[:, 3], 0, height)
    total = integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0]
    area = np.maximum((spots[:, 2] - spots[:, 0]) * (spots[:, 3] - spots[:, 1]), 1)
    return total / area


def _grid(request: LabelRequest, width: int, height: int, step: int = 6) -> np.ndarray:
    """Every box position in the frame on a coarse grid, by distance from the anchor (the last resort)."""
    a = request.anchor
    xs = np.arange(0, width - request.width + 1, step)
    ys = np.arange(0, height - request.height + 1, step)
    gx, gy = np.meshgrid(xs, ys)
    x0, y0 = gx.ravel(), gy.ravel()
    nx = np.clip(a.x, x0, x0 + request.width - 1)
    ny = np.clip(a.y, y0, y0 + request.height - 1)
    distance = np.hypot(nx - a.x, ny - a.y)
    order = np.argsort(distance, kind="stable")
    return np.column_stack(
        [x0[order], y0[order], x0[order] + request.width, y0[order] + request.height, distance[order]]
    ).astype(np.int64)


def place_labels(
    requests: list[LabelRequest],
    markers: list[Marker],
    width: int,
    height: int,
    ink: np.ndarray | None = None,
    blocked: list[Box] | None = None,
) -> list[Placement]:
    """Boxes for every label, none overlapping another or any marker, all inside the frame (see the module doc).

    ``markers`` are every mark on the image no label may cover (the requests' own anchors are added to them);
    ``ink`` is an optional uint8 mask (height, width) of drawn path pixels labels should avoid covering;
    ``blocked`` are regions no label may enter (a detail inset, its caption). Returns the placements in the order
    of ``requests``.
    """
    keys = [r.key for r in requests]
    if len(set(keys)) != len(keys):
        raise ValueError(f"label keys must be unique, got {keys}")
    all_markers = list(markers) + [r.anchor for r in requests]
    integral = None
    if ink is not None:
        integral = _integral(ink > 0)
    placed: list[Box] = list(blocked or [])
    result: dict[str, Placement] = {}
    for request in _crowding(requests):
        best: Placement | None = None
        own = _own_line(request.own)
        for search in (_spots, _grid):
            spots = search(request, width, height)
            if len(spots) == 0:
                continue
            free = _free(spots, placed, all_markers, width, height) & _off_own_line(spots, own)
            if not free.any():
                continue
            candidates = spots[free]
            cost = candidates[:, 4] + INK_WEIGHT * _ink_share(candidates, integral, width, height)
            pick = candidates[int(np.argmin(cost))]  # argmin keeps the first (nearest) of equal costs
            box = Box(int(pick[0]), int(pick[1]), int(pick[2]), int(pick[3]))
            best = Placement(request.key, box, request.anchor, _needs_leader(box, request.anchor), True)
            break
        if best is None:
            best = _least_overlap(request, placed, all_markers, width, height)
        placed.append(best.box)
        result[request.key] = best
    return [result[k] for k in keys]


def _own_line(own: np.ndarray | None) -> np.ndarray | None:
    """A label's own line sampled every ``OWN_SPACING`` pixels (a box cannot slip between two samples)."""
    if own is None or len(own) == 0:
        return None
    return densify(np.asarray(own, dtype=np.float64).reshape(-1, 2), OWN_SPACING)


def _needs_leader(box: Box, anchor: Marker) -> bool:
    nx, ny = box.nearest(anchor.x, anchor.y)
    return math.hypot(nx - anchor.x, ny - anchor.y) > anchor.radius + LEADER_FROM


def _least_overlap(
    request: LabelRequest, placed: list[Box], markers: list[Marker], width: int, height: int
) -> Placement:
    """No free spot anywhere: the in-frame spot that touches the fewest labels and markers (marked not clear)."""
    spots = _grid(request, width, height, step=4)
    if len(spots) == 0:  # the label is larger than the frame: pin it to the corner
        box = Box(0, 0, request.width, request.height)
        return Placement(request.key, box, request.anchor, True, False)
    hits = np.zeros(len(spots), dtype=np.int64)
    for b in placed:
        hits += ~(
            (spots[:, 2] + GAP <= b.x0)
            | (b.x1 + GAP <= spots[:, 0])
            | (spots[:, 3] + GAP <= b.y0)
            | (b.y1 + GAP <= spots[:, 1])
        )
    for m in markers:
        nx = np.clip(m.x, spots[:, 0], spots[:, 2] - 1)
        ny = np.clip(m.y, spots[:, 1], spots[:, 3] - 1)
        hits += (nx - m.x) ** 2 + (ny - m.y) ** 2 < (m.radius + GAP) ** 2
    pick = spots[int(np.argmin(hits))]
    box = Box(int(pick[0]), int(pick[1]), int(pick[2]), int(pick[3]))
    return Placement(request.key, box, request.anchor, _needs_leader(box, request.anchor), False)


def _integral(mask: np.ndarray) -> np.ndarray:
    """Summed-area table with a zero first row and column: box sums in O(1)."""
    return cv2.integral(mask.astype(np.uint8), sdepth=cv2.CV_32S).astype(np.int64)


def colliding_pairs(placements: list[Placement]) -> tuple[int, int]:
    """(label pairs that collide, label pairs): a pair collides when the boxes intersect or either label covers
    the other's anchor marker. Measured on the boxes as drawn, with no gap: what the legibility benchmark reports.
    """
    pairs = bad = 0
    for i, a in enumerate(placements):
        for b in placements[i + 1 :]:
            pairs += 1
            if (
                a.box.intersects(b.box)
                or a.box.touches_circle(b.anchor.x, b.anchor.y, b.anchor.radius)
                or b.box.touches_circle(a.anchor.x, a.anchor.y, a.anchor.radius)
            ):
                bad += 1
    return bad, pairs
