"""The overlays that turn candidates into a visual prompt, drawn on a rendered view, and what was drawn where.

Sizes are chosen for the image the model receives, not the one we render: the layout of three 640×480 views is
1928 px wide and Claude scales it to 1568 px (×0.81; the README's "What a provider does to the image"), so a 4 px
path stays ≥ 3 px, an endpoint dot 11 px across and a label's text about 10 px tall.

- A path is drawn in its palette colour over a black and a white outline (visible on any body, whatever its colour:
  a yellow path over the yellow sponge, a blue one over the blue links); parts hidden behind scene geometry (depth
  test against the depth buffer) are drawn thinner and dashed. Longer paths are drawn first, so the short ones that
  crowd the TCP stay on top.
- An arrow head just before the endpoint gives the direction; the endpoint is a filled dot (a hollow ring when the
  endpoint itself is hidden behind geometry); the TCP where every path starts is a black-and-white ring.
- Labels (candidate ids, Set-of-Mark numbers) are placed by ``services.render.labels.place_labels``: never on another label
  or on any marker, always inside the frame, with a leader line when pushed away from a crowded anchor; a
  candidate's label outward, ahead of its path, never on its own line. A candidate's label is a box in its colour
  with its id; a mark is a white box with its number.
- The detail inset (``shared.inset``): drawn by the renderer like a view, then framed, captioned ``detail xN`` and
  given a scale bar here (``inset_furniture``, ``paste_inset``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from services.render.labels import Box, LabelRequest, Marker, Placement, place_labels
from shared import palette
from shared.cameras import Camera
from shared.geometry import densify
from shared.inset import Inset, scale_bar
from shared.messages import Segment

OCCLUSION_MARGIN = 0.015  # metres: a path point this far behind the visible surface counts as hidden
NEAR = 0.05  # metres: points closer to the camera plane than this are not drawn
PATH_WIDTH = 4
HIDDEN_WIDTH = 1
ENDPOINT_RADIUS = 6
MARKER_KEEPOUT = ENDPOINT_RADIUS + 2  # the dot and its outline
TCP_RADIUS = 10
MARK_DOT = 3
ARROW_LENGTH = 11
ARROW_HALF_WIDTH = 6
MIN_ARROW_PATH = 12.0  # pixels: a shorter path gets no arrow head (it would hide the path)
# Pixels: a label's outward direction is its path's over this last stretch before the anchor.
ARRIVAL_PX = 15.0
FONT = cv2.FONT_HERSHEY_SIMPLEX
LABEL_SCALE, LABEL_THICKNESS, LABEL_PAD = 0.6, 2, 3
MARK_SCALE, MARK_THICKNESS, MARK_PAD = 0.5, 1, 3
BLACK, WHITE = (20, 20, 20), (255, 255, 255)


@dataclass
class DrawnCandidate:
    """One candidate as drawn in one view."""

    id: int
    path_px: float  # projected length of the path inside the frame, in pixels
    endpoint: tuple[float, float] | None  # pixel, None when behind the camera
    endpoint_in_frame: bool
    endpoint_visible: bool  # passes the depth test (not behind any geometry by more than the margin)
    distance: float  # camera depth of the endpoint, metres
    label: Placement | None  # None when no part of the path is in the frame


@dataclass
class Drawn:
    """What one view's overlays put where: what ``ag bench legibility`` measures."""

    camera: Camera
    candidates: list[DrawnCandidate] = field(default_factory=list)
    marks: list[Placement] = field(default_factory=list)  # Set-of-Mark numbers, key "mark:<n>"
    markers: list[Marker] = field(default_factory=list)  # every marker no label may cover

    @property
    def labels(self) -> list[Placement]:
        return [c.label for c in self.candidates if c.label is not None] + self.marks


def _pt(p: np.ndarray) -> tuple[int, int]:
    return round(float(p[0])), round(float(p[1]))


def _luminance(rgb: tuple[int, int, int]) -> float:
    r, g, b = rgb
    return (0.2126 * r + 0.7152 * g + 0.0722 * b) / 255.0


def _text_size(text: str, scale: float, thickness: int, pad: int) -> tuple[int, int, int]:
    (tw, th), base = cv2.getTextSize(text, FONT, scale, thickness)
    return tw + 2 * pad, th + base + 2 * pad - 1, base


class _Path:
    """A candidate's projected, depth-tested path (``covered``: the detail insets over the view, which hide what
    lies under them: those points count as out of the frame)."""

    def __init__(
        self, camera: Camera, depth: np.ndarray, segment: Segment, covered: tuple[Inset, ...] = ()
    ) -> None:
        self.segment = segment
        points = densify(segment.waypoints, 0.005)
        self.pixels, self.distances = camera.project(points)
        self.front = self.distances > NEAR
        u = np.clip(np.round(self.pixels[:, 0]).astype(int), 0, camera.width - 1)
        v = np.clip(np.round(self.pixels[:, 1]).astype(int), 0, camera.height - 1)
        self.inside = (
            self.front
            & (self.pixels[:, 0] >= 0)
            & (self.pixels[:, 0] < camera.width)
            & (self.pixels[:, 1] >= 0)
            & (self.pixels[:, 1] < camera.height)
        )
        for inset in covered:
            self.inside &= ~inset.covers(self.pixels)
        self.visible = self.front & (self.distances <= depth[v, u] + OCCLUSION_MARGIN)
        steps = np.linalg.norm(np.diff(self.pixels, axis=0), axis=1)
        both = self.inside[:-1] & self.inside[1:]
        self.length_px = float(steps[both].sum()) if len(steps) else 0.0

    def runs(self, mask: np.ndarray) -> list[np.ndarray]:
        """Consecutive point runs (as int pixel arrays) where ``mask`` holds, points in front of the camera only."""
        keep = mask & self.front
        out, start = [], None
        for k, flag in enumerate(np.append(keep, False)):
            if flag and start is None:
                start = k
            elif not flag and start is not None:
                if k - start >= 2:
                    out.append(np.round(self.pixels[start:k]).astype(np.int32))
                start = None
        return out


def _dashes(run: np.ndarray, dash: float = 7.0) -> list[np.ndarray]:
    """Every other ``dash``-pixel piece of a polyline."""
    lengths = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(run, axis=0), axis=1))])
    pieces = []
    for start in np.arange(0.0, lengths[-1], 2 * dash):
        idx = np.nonzero((lengths >= start) & (lengths <= start + dash))[0]
        if len(idx) >= 2:
            pieces.append(run[idx])
    return pieces


def draw_paths(
    image: np.ndarray,
    camera: Camera,
    depth: np.ndarray,
    segments: list[Segment],
    covered: tuple[Inset, ...] = (),
) -> tuple[list[_Path], np.ndarray]:
    """Every candidate's outlined path and arrow head; returns the paths and the ink mask labels avoid."""
    ink = np.zeros(image.shape[:2], dtype=np.uint8)
    paths = [_Path(camera, depth, s, covered) for s in segments]
    for path in sorted(paths, key=lambda p: (-p.length_px, p.segment.id)):
        rgb = palette.colour_rgb(path.segment.id)
        for run in path.runs(path.visible):
            cv2.polylines(image, [run], False, WHITE, PATH_WIDTH + 5, cv2.LINE_AA)
            cv2.polylines(image, [run], False, BLACK, PATH_WIDTH + 2, cv2.LINE_AA)
            cv2.polylines(image, [run], False, rgb, PATH_WIDTH, cv2.LINE_AA)
            cv2.polylines(ink, [run], False, 1, PATH_WIDTH + 5)
        for run in path.runs(~path.visible):
            for dash in _dashes(run):
                cv2.polylines(image, [dash], False, BLACK, HIDDEN_WIDTH + 2, cv2.LINE_AA)
                cv2.polylines(image, [dash], False, rgb, HIDDEN_WIDTH, cv2.LINE_AA)
            cv2.polylines(ink, [run], False, 1, HIDDEN_WIDTH + 2)
        _arrow_head(image, path, rgb)
    return paths, ink


def _arrow_head(image: np.ndarray, path: _Path, rgb: tuple[int, int, int]) -> None:
    """A filled triangle whose tip touches the endpoint dot, along the path's last projected stretch."""
    if path.length_px < MIN_ARROW_PATH or not path.front[-1]:
        return
    end = path.pixels[-1]
    back = path.pixels[:-1][path.front[:-1]]
    gaps = np.linalg.norm(back - end, axis=1)
    far = np.nonzero(gaps >= ENDPOINT_RADIUS + ARROW_LENGTH)[0]
    if len(far) == 0:
        return
    direction = end - back[far[-1]]
    direction /= np.linalg.norm(direction)
    normal = np.array([-direction[1], direction[0]])
    tip = end - direction * (ENDPOINT_RADIUS + 1)
    base = tip - direction * ARROW_LENGTH
    triangle = np.array([tip, base + normal * ARROW_HALF_WIDTH, base - normal * ARROW_HALF_WIDTH])
    polygon = np.round(triangle * 16).astype(np.int32)
    cv2.fillConvexPoly(image, polygon, rgb, cv2.LINE_AA, shift=4)
    cv2.polylines(image, [polygon], True, BLACK, 1, cv2.LINE_AA, shift=4)


def draw_tcp(image: np.ndarray, camera: Camera, tcp: np.ndarray) -> Marker | None:
    pixels, distances = camera.project(np.asarray(tcp)[None, :])
    u, v = pixels[0]
    if distances[0] <= NEAR or not (0 <= u < camera.width and 0 <= v < camera.height):
        return None
    cv2.circle(image, _pt(pixels[0]), 7, WHITE, 2, cv2.LINE_AA)
    cv2.circle(image, _pt(pixels[0]), 9, BLACK, 1, cv2.LINE_AA)
    return Marker(float(u), float(v), TCP_RADIUS)


def _anchor(path: _Path, camera: Camera) -> tuple[Marker | None, bool]:
    """Where a candidate's label points: its endpoint dot, or the last in-frame point of a path leaving the frame."""
    end = path.pixels[-1]
    if path.inside[-1]:
        return Marker(float(end[0]), float(end[1]), MARKER_KEEPOUT), True
    inside = np.nonzero(path.inside)[0]
    if len(inside) == 0:
        return None, False
    last = path.pixels[inside[-1]]
    return Marker(float(last[0]), float(last[1]), 3.0), False


def draw_endpoints(image: np.ndarray, paths: list[_Path], camera: Camera) -> list[tuple[Marker | None, bool]]:
    anchors = []
    for path in paths:
        marker, at_end = _anchor(path, camera)
        anchors.append((marker, at_end))
        if marker is None or not at_end:
            continue
        rgb = palette.colour_rgb(path.segment.id)
        centre = _pt(path.pixels[-1])
        if path.visible[-1]:
            cv2.circle(image, centre, ENDPOINT_RADIUS, rgb, -1, cv2.LINE_AA)
        else:  # the endpoint is behind something: a ring, so the dot does not read as lying on the occluder
            cv2.circle(image, centre, ENDPOINT_RADIUS - 1, WHITE, -1, cv2.LINE_AA)
            cv2.circle(image, centre, ENDPOINT_RADIUS - 1, rgb, 3, cv2.LINE_AA)
        cv2.circle(image, centre, ENDPOINT_RADIUS + 1, BLACK, 1, cv2.LINE_AA)
    return anchors


def _leader(image: np.ndarray, placement: Placement, rgb: tuple[int, int, int], outline: bool) -> None:
    if not placement.leader:
        return
    a = placement.anchor
    bx, by = placement.box.nearest(a.x, a.y)
    d = math.hypot(bx - a.x, by - a.y)
    if d < 1e-6:
        return
    # From the marker's edge, so the line never covers the dot it names.
    sx, sy = a.x + (bx - a.x) * a.radius / d, a.y + (by - a.y) * a.radius / d
    start, end = (round(sx), round(sy)), (round(bx), round(by))
    if outline:
        cv2.line(image, start, end, BLACK, 4, cv2.LINE_AA)
    cv2.line(image, start, end, rgb, 2 if outline else 1, cv2.LINE_AA)


@dataclass(frozen=True)
class _Style:
    scale: float
    thickness: int
    pad: int


CANDIDATE_STYLE = _Style(LABEL_SCALE, LABEL_THICKNESS, LABEL_PAD)
MARK_STYLE = _Style(MARK_SCALE, MARK_THICKNESS, MARK_PAD)


def _box(
    image: np.ndarray,
    box: Box,
    fill: tuple[int, int, int],
    text: str,
    ink: tuple[int, int, int],
    style: _Style,
) -> None:
    cv2.rectangle(image, (box.x0, box.y0), (box.x1 - 1, box.y1 - 1), fill, -1)
    cv2.rectangle(image, (box.x0, box.y0), (box.x1 - 1, box.y1 - 1), BLACK, 1)
    _, _, base = _text_size(text, style.scale, style.thickness, style.pad)
    origin = (box.x0 + style.pad, box.y1 - style.pad - base)
    cv2.putText(image, text, origin, FONT, style.scale, ink, style.thickness, cv2.LINE_AA)


def _arrival(path: _Path, marker: Marker) -> tuple[tuple[float, float] | None, np.ndarray]:
    """The direction (unit, image) the drawn path arrives in at its label's anchor, and the path's drawn pixels."""
    drawn = path.pixels[path.front]
    anchor = np.array([marker.x, marker.y])
    # The path up to its anchor (the endpoint, or the last point in the frame), then the stretch before it.
    upto = int(np.argmin(np.linalg.norm(drawn - anchor, axis=1))) if len(drawn) else 0
    back = drawn[: upto + 1]
    gaps = np.linalg.norm(back - anchor, axis=1)
    far = np.nonzero(gaps >= ARRIVAL_PX)[0]
    start = back[far[-1]] if len(far) else (back[0] if len(back) else anchor)
    heading = anchor - start
    norm = float(np.linalg.norm(heading))
    direction = (float(heading[0] / norm), float(heading[1] / norm)) if norm > 1.0 else None
    return direction, drawn


def label_all(
    image: np.ndarray,
    drawn: Drawn,
    paths: list[_Path],
    anchors: list[tuple[Marker | None, bool]],
    marks: list[tuple[int, np.ndarray]],
    ink: np.ndarray,
    blocked: list[Box] | None = None,
) -> None:
    """Place and draw every candidate label and Set-of-Mark number (``marks``: number, world position); no label
    enters a ``blocked`` box, and a mark under one is not drawn (the detail inset covers it)."""
    camera = drawn.camera
    requests: list[LabelRequest] = []
    texts: dict[str, tuple[str, tuple[int, int, int]]] = {}
    for path, (marker, _) in zip(paths, anchors, strict=True):
        if marker is None:
            continue
        text = palette.label(path.segment.id)
        w, h, _ = _text_size(text, LABEL_SCALE, LABEL_THICKNESS, LABEL_PAD)
        direction, own = _arrival(path, marker)
        requests.append(LabelRequest(text, marker, w, h, direction, own))
        texts[text] = (text, palette.colour_rgb(path.segment.id))
    mark_keys = []
    for number, position in marks:
        pixels, distances = camera.project(np.asarray(position)[None, :])
        u, v = pixels[0]
        if distances[0] <= NEAR or not (0 <= u < camera.width and 0 <= v < camera.height):
            continue
        if any(b.x0 <= u < b.x1 and b.y0 <= v < b.y1 for b in blocked or []):
            continue
        cv2.circle(image, _pt(pixels[0]), MARK_DOT, BLACK, -1, cv2.LINE_AA)
        cv2.circle(image, _pt(pixels[0]), MARK_DOT + 1, WHITE, 1, cv2.LINE_AA)
        key = f"mark:{number}"
        w, h, _ = _text_size(str(number), MARK_SCALE, MARK_THICKNESS, MARK_PAD)
        requests.append(LabelRequest(key, Marker(float(u), float(v), MARK_DOT + 2), w, h))
        mark_keys.append(key)
    placements = {
        p.key: p for p in place_labels(requests, drawn.markers, camera.width, camera.height, ink, blocked)
    }
    for key in mark_keys:  # marks first: candidate labels are what the model must read, they go on top
        p = placements[key]
        _leader(image, p, BLACK, outline=False)
        _box(image, p.box, WHITE, key.split(":")[1], BLACK, MARK_STYLE)
        drawn.marks.append(p)
    for key, (text, rgb) in texts.items():
        p = placements[key]
        _leader(image, p, rgb, outline=True)
        _box(image, p.box, rgb, text, BLACK if _luminance(rgb) > 0.45 else WHITE, CANDIDATE_STYLE)
    labels = {p.key: p for p in placements.values()}
    for path, (marker, at_end) in zip(paths, anchors, strict=True):
        end = path.pixels[-1]
        drawn.candidates.append(
            DrawnCandidate(
                id=path.segment.id,
                path_px=path.length_px,
                endpoint=(float(end[0]), float(end[1])) if path.front[-1] else None,
                endpoint_in_frame=at_end,
                endpoint_visible=bool(path.visible[-1]),
                distance=float(path.distances[-1]),
                label=labels.get(palette.label(path.segment.id)) if marker is not None else None,
            )
        )


INSET_BORDER = 3  # pixels: a white frame inside a black line, so the inset reads as a picture in the picture
SCALE_BAR_MAX = 0.35  # the scale bar is at most this share of the inset's width


def inset_furniture(image: np.ndarray, camera: Camera, inset: Inset, tcp: np.ndarray) -> list[Box]:
    """The inset's caption (``detail xN``, top left) and scale bar (bottom left), drawn on the inset's image;
    returns their boxes, which no label may enter."""
    zoom = f"{inset.zoom:g}"
    caption = f"detail x{zoom}"
    w, h, _ = _text_size(caption, MARK_SCALE, MARK_THICKNESS, MARK_PAD)
    top = INSET_BORDER + 1
    caption_box = Box(top, top, top + w, top + h)
    _box(image, caption_box, WHITE, caption, BLACK, MARK_STYLE)
    boxes = [caption_box]
    metres, pixels = scale_bar(camera, tcp, SCALE_BAR_MAX * camera.width)
    if pixels >= 8:
        text = f"{metres * 100:g} cm" if metres >= 0.01 else f"{metres * 1000:g} mm"
        tw, th, _ = _text_size(text, MARK_SCALE, MARK_THICKNESS, MARK_PAD)
        x0, y1 = INSET_BORDER + 4, camera.height - INSET_BORDER - 4
        bar_y = y1 - 3
        text_box = Box(x0 + round(pixels) + 4, y1 - th, x0 + round(pixels) + 4 + tw, y1)
        cv2.line(image, (x0, bar_y), (x0 + round(pixels), bar_y), BLACK, 5)
        cv2.line(image, (x0, bar_y), (x0 + round(pixels), bar_y), WHITE, 3)
        for x in (x0, x0 + round(pixels)):
            cv2.line(image, (x, bar_y - 5), (x, bar_y + 2), BLACK, 2)
        _box(image, text_box, WHITE, text, BLACK, MARK_STYLE)
        boxes += [Box(x0 - 2, bar_y - 7, x0 + round(pixels) + 3, y1), text_box]
    return boxes


def paste_inset(image: np.ndarray, inset: Inset, detail: np.ndarray) -> None:
    """The inset's image into its box of the view, framed."""
    x0, y0, x1, y1 = inset.box
    image[y0:y1, x0:x1] = detail
    cv2.rectangle(image, (x0, y0), (x1 - 1, y1 - 1), BLACK, 1)
    cv2.rectangle(image, (x0 + 1, y0 + 1), (x1 - 2, y1 - 2), WHITE, INSET_BORDER - 1)
