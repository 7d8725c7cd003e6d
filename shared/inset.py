"""The detail inset: a magnified view of the gripper's neighbourhood in a corner of a view (issue 32).

A grasp or a placement proposes centimetre moves: drawn 7-20 px long in a view of the whole workspace, shorter
than their own labels, so their direction cannot be read. The inset shows the region around the TCP through the
same camera, ``zoom`` times closer: a crop of a sharper render of that very view (``Camera.crop``: the same eye and
line of sight, so every direction and every occlusion is the view's own), pasted into the corner it covers least,
framed, captioned ``detail xN`` and given a scale bar.

Everything here is geometry, so the render farm that draws the inset and the oracle evaluator that perceives it
plan the same ones (``plan_insets``):

- the candidates it is for are those the view itself does not show at a readable length: a path shorter than
  ``min_path_px`` in the frame, or one whose endpoint leaves the frame;
- of the magnifications in ``zooms``, each with the TCP at the inset's centre or shifted a quarter of its size
  toward any side or corner (``OFFSETS``: moves that all go one way get the room they go into), and leaving a
  corner clear of the magnified region, the one that makes the most of them readable in the inset (their path at
  least ``min_path_px`` inside it and their endpoint in it) wins, the smaller zoom and then the centred crop on a
  tie; none that makes one readable: no inset (the view shows everything at a readable scale already, or nothing
  helps);
- the corner is the one whose box covers the fewest drawn path points and endpoints (and the caller's ``avoid``
  points: the Set-of-Mark anchors), never the region it magnifies (nor within ``SOURCE_CLEARANCE`` of it); the
  order top-right, top-left, bottom-right, bottom-left breaks ties;
- up to ``count`` insets (``plan_insets``): the next one is planned the same way for the candidates that neither
  the view nor the insets before it make readable, in a corner still free. A step's moves are sampled over a wide
  range of lengths (log-uniform from 1 cm), and one magnification reads one band of them: a crop close enough for
  a 1 cm move holds no 4 cm one. No inset covers the region any of them magnifies.

``[render.inset]`` (``InsetSpec``) switches it and sizes it; fusion sends it with every render request. The paper
draws none (``configs/paper.toml``: ``enabled = false``).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from pydantic import Field, field_validator

from shared.cameras import Camera
from shared.config import ConfigModel
from shared.geometry import densify

# A path this long on screen can be read (about two and a half label heights at 640x480: a direction is judged
# against the objects around it): the inset's target, the legibility benchmark's threshold, and the length below
# which the oracle evaluator perceives a candidate with more noise (services/evaluator/perception.py).
READABLE_PATH_PX = 48.0
NEAR = 0.05  # metres: points nearer the camera plane than this are not drawn (the overlay's limit)
MARGIN = 6  # pixels between the inset's box and the view's edge
SOURCE_CLEARANCE = 8  # pixels the inset keeps away from the region it magnifies
PATH_SPACING = 0.005  # metres: the paths are sampled as the overlay samples them
ENDPOINT_COST = 20.0  # an endpoint (or an avoided point) under the inset costs as much as 20 path points
CORNERS = ("top-right", "top-left", "bottom-right", "bottom-left")
# Where the TCP may sit in the inset, as offsets from its centre in shares of its size: centred first (it wins a
# tie), then a quarter toward each side and corner, so the TCP stays in the middle half of the inset.
OFFSETS = (
    (0.0, 0.0),
    *((dx, dy) for dx in (-0.25, 0.0, 0.25) for dy in (-0.25, 0.0, 0.25) if (dx, dy) != (0.0, 0.0)),
)


class InsetSpec(ConfigModel):
    """``[render.inset]``: the detail inset of every view (this module's doc)."""

    enabled: bool = Field(True, description="draw a detail inset where it makes a short candidate readable")
    size: float = Field(0.4, ge=0.2, le=0.6, description="the inset's width as a share of the view's width")
    zooms: tuple[float, ...] = Field(
        (2.0, 3.0, 4.0, 6.0, 8.0), min_length=1, description="the magnifications it chooses from"
    )
    count: int = Field(
        2,
        ge=1,
        le=3,
        description="the most insets a view carries: each next one reads, at its own zoom, the candidates the view "
        "and the insets before it leave unread",
    )
    min_path_px: float = Field(
        READABLE_PATH_PX,
        gt=0,
        le=400,
        description="a path this long (pixels) can be read: what the inset brings short candidates to "
        "(ag bench legibility's default threshold)",
    )

    def requested(self) -> InsetSpec | None:
        """What a render request carries: this spec when the inset is on, else None (none is drawn)."""
        return self if self.enabled else None

    def per_view(self) -> int:
        """The most insets a view carries (``AssessRequest.insets``): ``count``, or 0 when the inset is off."""
        return self.count if self.enabled else 0

    @field_validator("zooms")
    @classmethod
    def _magnifies(cls, zooms: tuple[float, ...]) -> tuple[float, ...]:
        if any(not 1.0 < z <= 16.0 for z in zooms) or len(set(zooms)) != len(zooms):
            raise ValueError(f"zooms must be distinct magnifications in (1, 16], got {list(zooms)}")
        return tuple(sorted(zooms))


@dataclass(frozen=True)
class Inset:
    """Where a view's inset goes, what it shows and for whom."""

    zoom: float
    box: tuple[int, int, int, int]  # x0, y0, x1, y1 in the view: where the inset is pasted
    source: tuple[float, float, float, float]  # x0, y0, x1, y1 in the view: the region it magnifies
    camera: Camera  # the view's camera cropped to ``source``, at the inset's resolution
    readable: tuple[int, ...]  # the candidates it makes readable that the view alone does not
    corner: str

    def covers(self, pixels: np.ndarray) -> np.ndarray:
        """Which view pixels (n, 2) lie under the inset."""
        return _inside(pixels, np.array([self.box]))[0]


def inset_size(spec: InsetSpec, width: int, height: int) -> tuple[int, int]:
    """The inset's pixel size in a view of ``width`` x ``height`` (the view's aspect)."""
    w = round(spec.size * width)
    return w, round(w * height / width)


@dataclass(frozen=True)
class Trace:
    """A path projected once by a view's camera: what any crop of that view draws of it follows without projecting
    again (a crop is the view's pixels shifted and scaled)."""

    pixels: np.ndarray  # (n, 2) the densified path's pixels in the view
    front: np.ndarray  # (n,) in front of the camera
    width: int
    height: int

    @classmethod
    def of(cls, camera: Camera, waypoints: np.ndarray, dense: np.ndarray | None = None) -> Trace:
        """``dense``: the waypoints already densified at ``PATH_SPACING`` (the same path seen by several views)."""
        if dense is None:
            dense = densify(np.asarray(waypoints, dtype=np.float64), PATH_SPACING)
        pixels, depth = camera.project(dense)
        return cls(pixels, depth > NEAR, camera.width, camera.height)

    def drawn(
        self, box: tuple[float, float, float, float] | None = None, scale: float = 1.0
    ) -> tuple[float, bool]:
        """How long the path is drawn inside ``box`` (view pixels x0, y0, x1, y1; the whole view by default), in
        pixels of an image that shows that box ``scale`` times larger, and whether its endpoint is inside."""
        whole = (0.0, 0.0, float(self.width), float(self.height))
        lengths, ends = drawn_in([self], np.array([box or whole]), np.array([scale]))
        return float(lengths[0, 0]), bool(ends[0, 0])

    def readable(
        self, min_path_px: float, box: tuple[float, float, float, float] | None = None, scale: float = 1.0
    ) -> bool:
        length, end_in = self.drawn(box, scale)
        return end_in and length >= min_path_px


def drawn_length(camera: Camera, waypoints: np.ndarray) -> tuple[float, bool]:
    """How long ``camera`` draws a path inside its frame (pixels), and whether its endpoint is in the frame."""
    return Trace.of(camera, waypoints).drawn()


def readable(camera: Camera, waypoints: np.ndarray, min_path_px: float) -> bool:
    """A path ``camera`` draws at least ``min_path_px`` long in its frame, its endpoint in the frame."""
    return Trace.of(camera, waypoints).readable(min_path_px)


def plan_insets(
    camera: Camera,
    paths: dict[int, np.ndarray],
    tcp: np.ndarray,
    spec: InsetSpec | None,
    avoid: np.ndarray | None = None,
    traces: dict[int, Trace] | None = None,
) -> tuple[Inset, ...]:
    """The insets of one view, in the order they were planned (this module's doc); none when no inset helps.
    ``paths``: each candidate's waypoints by id; ``tcp``: where every path starts (each inset's centre);
    ``avoid``: view pixels (n, 2) the insets should not cover; ``traces``: the paths already projected by
    ``camera`` (``Trace.of``), when the caller has them."""
    if spec is None or not spec.enabled or not paths:
        return ()
    width, height = camera.width, camera.height
    centre, depth = camera.project(np.asarray(tcp, dtype=np.float64)[None, :])
    u, v = centre[0]
    if depth[0] <= NEAR or not (0 <= u < width and 0 <= v < height):
        return ()  # the gripper is not in this view
    traces = traces or {key: Trace.of(camera, points) for key, points in paths.items()}
    keys = list(paths)
    lengths, ends = drawn_in([traces[key] for key in keys], np.array([(0.0, 0.0, width, height)]), np.ones(1))
    wanting = [
        key for key, ok in zip(keys, ends[0] & (lengths[0] >= spec.min_path_px), strict=True) if not ok
    ]
    w, h = inset_size(spec, width, height)
    corners = _corners(traces, avoid, width, height, w, h)
    crops = [(zoom, dx, dy) for zoom, (dx, dy) in itertools.product(spec.zooms, OFFSETS)]
    sources = []
    for zoom, dx, dy in crops:
        crop_w, crop_h = w / zoom, h / zoom
        cx, cy = u - dx * crop_w, v - dy * crop_h  # the TCP at (0.5 + dx, 0.5 + dy) of the inset
        sources.append((cx - crop_w / 2, cy - crop_h / 2, cx + crop_w / 2, cy + crop_h / 2))
    planned: list[Inset] = []
    while wanting and len(planned) < spec.count:
        inset = _next_inset(camera, traces, wanting, spec, crops, sources, corners, planned)
        if inset is None:
            break
        planned.append(inset)
        wanting = [key for key in wanting if key not in inset.readable]
    return tuple(planned)


def _next_inset(
    camera: Camera,
    traces: dict[int, Trace],
    wanting: list[int],
    spec: InsetSpec,
    crops: list[tuple[float, float, float]],
    sources: list[tuple[float, float, float, float]],
    corners: list[tuple[str, tuple[int, int, int, int]]],
    planned: list[Inset],
) -> Inset | None:
    """The inset that makes the most of ``wanting`` readable, in a corner ``planned`` leaves free, clear of every
    region an inset magnifies and magnifying none that an inset covers; None when none makes one readable."""
    w, h = inset_size(spec, camera.width, camera.height)
    taken = {inset.corner for inset in planned}
    free = [
        (name, box)
        for name, box in corners
        if name not in taken and all(_clear_of(box, inset.source) for inset in planned)
    ]
    # The crop draws the view's pixels inside its source, ``zoom`` times larger (``Camera.crop``): every crop's
    # reading of every wanting path from the one projection.
    lengths, ends = drawn_in(
        [traces[key] for key in wanting], np.array(sources), np.array([c[0] for c in crops])
    )
    reads = ends & (lengths >= spec.min_path_px)
    counts = reads.sum(axis=1).tolist()  # per crop, how many it makes readable: most crops are passed over
    best: tuple[int, tuple[str, tuple[int, int, int, int]], tuple[int, ...]] | None = None
    for k, source in enumerate(sources):  # the first of the most readable, in zoom and then OFFSETS order
        if counts[k] == 0 or (best is not None and counts[k] <= len(best[2])):
            continue
        made = tuple(key for key, ok in zip(wanting, reads[k].tolist(), strict=True) if ok)
        if not all(_clear_of(inset.box, source) for inset in planned):
            continue  # an inset already drawn would hide part of what this one magnifies
        corner = next(((name, box) for name, box in free if _clear_of(box, source)), None)
        if corner is not None:  # else every free corner would hide the region it magnifies
            best = (k, corner, made)
    if best is None:
        return None
    k, corner, made = best
    zoom, source = crops[k][0], sources[k]
    cropped = camera.crop(source[0], source[1], w / zoom, w, h)
    return Inset(zoom, corner[1], source, cropped, made, corner[0])


def _inside(pixels: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(boxes, points): which pixels (n, 2) lie in each box (m, 4: x0, y0, x1, y1; x0 <= x < x1)."""
    u, v = pixels[:, 0], pixels[:, 1]
    x0, y0, x1, y1 = (boxes[:, k : k + 1] for k in range(4))
    return (u >= x0) & (u < x1) & (v >= y0) & (v < y1)


def drawn_in(traces: list[Trace], boxes: np.ndarray, scales: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(boxes, paths) twice: how long each box (m, 4, view pixels) draws each path, in pixels of an image that
    shows the box ``scales`` (m,) times larger, and whether the path's endpoint is in it. One projection serves
    the view itself and every crop of it."""
    pixels = np.vstack([t.pixels for t in traces])
    front = np.concatenate([t.front for t in traces])
    owner = np.repeat(np.arange(len(traces)), [len(t.pixels) for t in traces])
    last = np.cumsum([len(t.pixels) for t in traces]) - 1
    inside = front & _inside(pixels, boxes)  # (boxes, points)
    steps = np.linalg.norm(np.diff(pixels, axis=0), axis=1)
    same = owner[:-1] == owner[1:]  # a step within one path, not from one path's end to the next one's start
    counted = inside[:, :-1] & inside[:, 1:] & same
    # Per (box, path) bin, the counted steps summed in order: bincount over the flattened pairs, which adds in the
    # same order as np.add.at did (the same sums, bit for bit) at a tenth of its cost.
    paths = len(traces)
    bins = (np.arange(len(boxes))[:, None] * paths + owner[None, :-1]).ravel()
    lengths = np.bincount(bins, weights=(counted * steps).ravel(), minlength=len(boxes) * paths)
    return lengths.reshape(len(boxes), paths) * np.asarray(scales, dtype=np.float64)[:, None], inside[:, last]


def _corners(
    traces: dict[int, Trace], avoid: np.ndarray | None, width: int, height: int, w: int, h: int
) -> list[tuple[str, tuple[int, int, int, int]]]:
    """The corner boxes, the one that hides the least of what is drawn first (``CORNERS`` order on a tie)."""
    points = [t.pixels[t.front] for t in traces.values()]
    every = np.vstack(points) if points else np.zeros((0, 2))
    ends = np.array([pixels[-1] for pixels in points if len(pixels)]).reshape(-1, 2)
    if avoid is not None and len(avoid):
        ends = np.vstack([ends, np.asarray(avoid, dtype=np.float64).reshape(-1, 2)])
    x_left, x_right = MARGIN, width - MARGIN - w
    y_top, y_bottom = MARGIN, height - MARGIN - h
    if x_right < x_left or y_bottom < y_top:
        return []  # a view too small for an inset
    origins = {
        "top-right": (x_right, y_top),
        "top-left": (x_left, y_top),
        "bottom-right": (x_right, y_bottom),
        "bottom-left": (x_left, y_bottom),
    }
    ranked = []
    for k, name in enumerate(CORNERS):
        x0, y0 = origins[name]
        box = (x0, y0, x0 + w, y0 + h)
        ranked.append((_under(every, box) + ENDPOINT_COST * _under(ends, box), k, name, box))
    return [(name, box) for _, _, name, box in sorted(ranked)]


def _clear_of(box: tuple[int, int, int, int], source: tuple[float, float, float, float]) -> bool:
    """The box keeps ``SOURCE_CLEARANCE`` from the region the inset magnifies (it would hide it otherwise)."""
    c = SOURCE_CLEARANCE
    return (
        box[2] + c <= source[0]
        or source[2] + c <= box[0]
        or box[3] + c <= source[1]
        or source[3] + c <= box[1]
    )


def _under(pixels: np.ndarray, box: tuple[int, int, int, int]) -> float:
    return float(np.count_nonzero(_inside(pixels, np.array([box]))))


def scale_bar(camera: Camera, tcp: np.ndarray, longest_px: float) -> tuple[float, float]:
    """A round length (metres) and its pixels at the TCP's depth in ``camera``: the longest of 5 mm, 1, 2, 5 and
    10 cm drawn no longer than ``longest_px``."""
    side = camera.view[0, :3]  # the image's x axis in the world
    per_metre = 0.0
    tcp = np.asarray(tcp, dtype=np.float64)
    pixels, depth = camera.project(np.vstack([tcp, tcp + 0.01 * side]))
    if np.all(depth > NEAR):
        per_metre = float(np.linalg.norm(pixels[1] - pixels[0])) / 0.01
    choice = (0.005, 0.0)
    for metres in (0.005, 0.01, 0.02, 0.05, 0.10):
        if metres * per_metre <= longest_px:
            choice = (metres, metres * per_metre)
    return choice
