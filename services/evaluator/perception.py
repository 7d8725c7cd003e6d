"""How the oracle evaluator perceives a view: a model of seeing, from each view's geometry, per criterion.

The oracle knows the true scores (privileged state); what it answers for a view is what that view lets it see. Every
effect below follows from the view's geometry, computed here for each candidate of the step, and none from the
variant or the prompt being asked (``tests/test_evaluator_oracle.py`` holds the model to that):

- the stage target hidden (``target_hidden``): outside the frame, or its top face occluded by other bodies or the
  arm (the share of its sample points whose line of sight is blocked);
- the candidate's endpoint out of frame (``out_of_frame``);
- foreshortening of the candidate's path (``foreshortening``): 1 - projected / true length, 0 seen side-on,
  1 end-on (a motion toward the camera cannot be judged for its length or its direction);
- the candidate's path hidden (``hidden_path``): the share of its sample points behind bodies or the arm (where
  the render draws a thin dashed line);
- the candidate's path drawn short (``short_path``): 1 - drawn length / 48 px, at least 0, where the drawn length
  is the longest of the path's in the view and in each of the view's detail insets (``shared.inset``, planned as
  the render farm plans them) that holds its endpoint: a line shorter than about two and a half label heights does
  not show which way it goes;
- confusion of neighbours (``confusion_px``): a candidate whose endpoint projects within a few pixels of another's
  is perceived partly as that one (the scores mix by ``0.5 exp(-gap / confusion_px)``; in an inset that holds its
  endpoint the gap is ``zoom`` times larger, the largest zoom of those that hold it).

Every factor is read through the camera the render farm draws the view with (``shared.framing``: a view framed on
the episode's workspace, or following the TCP), so the oracle perceives the image a VLM is sent.

A criterion's noise is ``noise * (1 + sum_f g_kf * factor_f)`` with its own sensitivities ``g_k``
(``CriterionPerception``): clearance (safety) needs the path and what is near it in sight, task alignment the
target, efficiency the path's true length and direction, plausibility the gripper's end pose. The orientation
relationship is perceived from the bodies' drawn axes: an align answer is a quarter turn off with probability
``relation_error * (1 - visibility)``, a tilt answer carries ``tilt_error_deg * (1 - visibility)`` of noise, where
visibility is how face-on the view shows the axes that relation is about (1 from above for a turn about the
vertical, 0 when an axis points at the camera).

Where the errors come from (``NoiseSource``): a VLM at temperature 0 is a deterministic function of its input, so the
same view of the same scene gets the same answer and a scene that moved a little gets a similar one. Each error is a
standard normal taken from a smooth Gaussian random field over a point of the scene (a candidate's endpoint for its
criteria, the TCP for the view's clarity and the orientation relation), one independent field per evaluator seed,
episode (task and reset seed), stage, view and criterion, with squared-exponential correlation
``exp(-d^2 / (2 correlation_m^2))`` between points ``d`` apart. ``fresh`` is the share of the variance drawn anew at
every question (sampling at temperature > 0); ``correlation_m = 0`` draws every error fresh (the model before
issue 26: no memory).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache, partial

import numpy as np

from shared.cameras import Camera
from shared.geometry import path_length, quat_to_matrix
from shared.inset import READABLE_PATH_PX, Inset, Trace, drawn_in
from shared.messages import (
    AXIS_ANGLE_DEG,
    CRITERIA,
    BodySpec,
    OrientationRelation,
    SceneSpec,
    Segment,
    TwinState,
)
from shared.settings.evaluator import OracleEvaluatorConfig
from shared.sim import cell, ur5e
from shared.sim.shapes import envelope_shape, half_height, primitive_distances, primitive_inside
from shared.tasks import TaskSpec, body_pose

RAY_STEP = 0.01  # metres between occlusion samples along a line of sight
ARM_RADIUS = 0.045  # the UR5e links as capsules between DH frame origins
GRIPPER_RADIUS = 0.035
AXIS_LENGTH = 0.07  # metres: the drawn axis triads' arrows (the renderer's length)
PATH_SAMPLES = (0.25, 0.5, 0.75, 1.0)  # where along a candidate's path its visibility is sampled
FACTORS = ("target_hidden", "out_of_frame", "foreshortening", "hidden_path", "short_path")
FIELD_FEATURES = 256  # random Fourier features per field: the marginal is within a few % of a standard normal


def distances(
    body: BodySpec, position: np.ndarray, orientation: np.ndarray, points: np.ndarray
) -> np.ndarray:
    """Signed distance of many points to a body's solid envelope (negative inside): boxes, cylinders, spheres; a
    compound or mesh as the envelope its ``size`` describes."""
    local = (points - position) @ quat_to_matrix(orientation)
    return primitive_distances(envelope_shape(body), body.size, local)


def _capsule_distances(a: np.ndarray, b: np.ndarray, points: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((points - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def arm_capsules(joints: list[float]) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """The arm as capsules (start, end, radius) between consecutive DH frame origins, and the gripper."""
    kin = ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
    frame = kin.world_base.copy()
    origins = [frame[:3, 3].copy()]
    for i in range(6):
        frame = frame @ ur5e.dh_transform(ur5e.DH_A[i], ur5e.DH_D[i], ur5e.DH_ALPHA[i], float(joints[i]))
        origins.append(frame[:3, 3].copy())
    tcp = (frame @ ur5e.FLANGE_TO_TCP)[:3, 3]
    capsules = [(origins[i], origins[i + 1], ARM_RADIUS) for i in range(len(origins) - 1)]
    capsules.append((origins[-1], tcp, GRIPPER_RADIUS))
    return capsules


def bounding_radius(body: BodySpec) -> float:
    """Radius of the sphere about the body's origin that holds its solid envelope (what ``distances`` measures)."""
    shape = envelope_shape(body)
    if shape == "box":
        return float(np.linalg.norm(np.asarray(body.size[:3]))) / 2
    if shape == "cylinder":
        return math.hypot(body.size[0], body.size[1] / 2)
    return float(body.size[0])


@dataclass(frozen=True)
class Occluders:
    """What can hide a line of sight in one state: every body at its pose and the arm's capsules, each with the
    sphere that bounds it. Built once per state (the eight views and both rounds of a step share it)."""

    names: tuple[str | None, ...]  # the body's name, None for an arm capsule
    centres: np.ndarray  # (m, 3) bounding spheres
    radii: np.ndarray  # (m,)
    inside: tuple[Callable[[np.ndarray], np.ndarray], ...]  # per solid: which of many points are inside it

    @classmethod
    def of(cls, scene: SceneSpec, state: TwinState) -> Occluders:
        poses = {b.name: (np.array(b.position), np.array(b.orientation)) for b in state.bodies}
        names: list[str | None] = []
        centres, radii = [], []
        inside: list[Callable[[np.ndarray], np.ndarray]] = []
        for body in scene.bodies:
            where, turn = poses.get(
                body.name, (np.array(body.pose.position), np.array(body.pose.orientation))
            )
            names.append(body.name)
            centres.append(where)
            radii.append(bounding_radius(body))
            # The pose's rotation once per state, not once per line of sight (the same matrix, the same answers).
            inside.append(
                partial(_inside_posed, envelope_shape(body), body.size, where, quat_to_matrix(turn))
            )
        for a, b, radius in arm_capsules(state.joints):
            names.append(None)
            centres.append((a + b) / 2)
            radii.append(float(np.linalg.norm(b - a)) / 2 + radius)
            inside.append(partial(_inside_capsule, a, b, radius))
        # A hair of slack on every sphere: a sample on a solid's surface is inside its sphere to rounding.
        return cls(tuple(names), np.array(centres).reshape(-1, 3), np.array(radii) + 1e-6, tuple(inside))

    def hidden(self, eye: np.ndarray, points: np.ndarray, exclude: set[str]) -> np.ndarray:
        """Per point, whether its line of sight from ``eye`` passes through a solid (a body not in ``exclude``,
        or the arm).

        Each ray stops 1.5 cm short of its point, so that the surface the point lies on and what touches it do
        not count: a geometric stand-in for the renderer's depth test. The rays are sampled every ``RAY_STEP``; a
        solid is tested only on the samples inside its bounding sphere (no sample outside it can be inside the
        solid), which gives the same answer as testing every sample at a small part of the cost.
        """
        if len(points) == 0:
            return np.zeros(0, dtype=bool)
        lengths = np.linalg.norm(points - eye, axis=1)
        count = max(2, int(float(lengths.max()) / RAY_STEP))
        stop = np.maximum(0.0, 1.0 - 0.015 / np.maximum(lengths, 1e-6))
        t = np.linspace(0.0, 1.0, count)[None, :] * stop[:, None]  # (rays, samples)
        samples = eye + t[:, :, None] * (points - eye)[:, None, :]
        # Per solid and ray: whether the ray (as sampled: up to its last sample) comes within the solid's sphere.
        ray = samples[:, -1, :] - eye
        along = np.clip(
            ((self.centres - eye) @ ray.T) / np.maximum(np.einsum("ij,ij->i", ray, ray), 1e-12), 0.0, 1.0
        )
        gap = np.linalg.norm(eye + along[:, :, None] * ray[None, :, :] - self.centres[:, None, :], axis=2)
        near = gap <= self.radii[:, None]
        blocked = np.zeros(len(points), dtype=bool)
        for k in np.flatnonzero(near.any(axis=1)):
            if self.names[k] in exclude:
                continue
            rays = np.flatnonzero(near[k])
            along_rays = samples[rays]
            offset = along_rays - self.centres[k]
            close = np.einsum("ijk,ijk->ij", offset, offset) <= self.radii[k] ** 2
            if not close.any():
                continue
            hits = np.zeros(close.shape, dtype=bool)
            hits[close] = self.inside[k](along_rays[close])
            blocked[rays[hits.any(axis=1)]] = True
        return blocked


def _inside_posed(
    shape: str, size: list[float], position: np.ndarray, rotation: np.ndarray, points: np.ndarray
) -> np.ndarray:
    """Which points lie inside a solid envelope (``distances``, with the pose's rotation matrix given)."""
    return primitive_inside(shape, size, (points - position) @ rotation)


def _inside_capsule(a: np.ndarray, b: np.ndarray, radius: float, points: np.ndarray) -> np.ndarray:
    return _capsule_distances(a, b, points) < radius


def _target_points(body: BodySpec, position: np.ndarray, orientation: np.ndarray) -> np.ndarray:
    """The target's top face: its centre and four points toward its rim (what a camera above must see)."""
    top = half_height(body)
    if envelope_shape(body) == "box":
        hx, hy = 0.35 * body.size[0], 0.35 * body.size[1]
    else:
        hx = hy = 0.35 * body.size[0]
    local = np.array([[0, 0, top], [hx, hy, top], [-hx, hy, top], [hx, -hy, top], [-hx, -hy, top]])
    return position + local @ quat_to_matrix(orientation).T


def target_occlusion(
    eye: np.ndarray, scene: SceneSpec, state: TwinState, target: str, occluders: Occluders | None = None
) -> float:
    """Share of the target's top-face sample points whose line of sight from ``eye`` passes through another body
    or the arm."""
    spec = next((b for b in scene.bodies if b.name == target), None)
    if spec is None:
        return 0.0
    position, orientation = body_pose(scene, state, target)
    occluders = occluders or Occluders.of(scene, state)
    return float(np.mean(occluders.hidden(eye, _target_points(spec, position, orientation), {target})))


def foreshortened(camera: Camera, start: np.ndarray, end: np.ndarray) -> float:
    """Projected over true length of the segment start-end (1: seen side-on; 0: end-on or behind the camera)."""
    return float(foreshortened_many(camera, np.asarray(start)[None, :], np.asarray(end)[None, :])[0])


def foreshortened_many(camera: Camera, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """``foreshortened`` of many segments (n, 3) -> (n,), projected in one call."""
    starts, ends = np.asarray(starts, dtype=np.float64), np.asarray(ends, dtype=np.float64)
    n = len(starts)
    if n == 0:
        return np.zeros(0)
    lengths = np.linalg.norm(ends - starts, axis=1)
    pixels, depth = camera.project(np.vstack([starts, ends]))
    depth = depth.reshape(2, n)
    expected = camera.focal_px * lengths / np.maximum(depth.mean(axis=0), 1e-12)
    drawn = np.linalg.norm(pixels[n:] - pixels[:n], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.clip(drawn / expected, 0.0, 1.0)
    ratio = np.where((depth <= 0.05).any(axis=0), 0.0, ratio)
    return np.where(lengths < 1e-6, 1.0, ratio)


@dataclass(frozen=True)
class ViewGeometry:
    """How one view shows one step: per candidate (arrays in the segments' order) and for the stage's target."""

    separation_px: np.ndarray  # projected gap from each endpoint to its nearest neighbour's (inf when alone)
    nearest: np.ndarray  # index of that neighbour (itself when alone)
    out_of_frame: np.ndarray  # 1 where the endpoint is outside the image or behind the camera
    foreshortening: np.ndarray  # 1 - projected / true path length (0 for a path too short to tell)
    measured: np.ndarray  # where the path is long enough for its foreshortening to mean something
    hidden_path: np.ndarray  # share of the path's sample points behind something
    # How long the path is drawn: in the view, or in its detail inset when that is longer.
    drawn_px: np.ndarray
    # 1 - drawn_px / READABLE_PATH_PX, at least 0: a path too short to read its direction.
    short_path: np.ndarray
    target_hidden: float  # 1 - (goal in frame) * (1 - occlusion of the stage target)
    occlusion: float  # the stage target's occluded share alone
    goal_in_frame: float  # 1 when the stage goal projects inside the image
    axes_visible: float  # how face-on the view shows the axes the stage's relation is about (1 without one)
    inset_zooms: tuple[
        float, ...
    ] = ()  # the view's detail insets' magnifications (shared/inset.py); none: no inset

    def factors(self) -> np.ndarray:
        """(n, 5): each candidate's factors in ``FACTORS`` order."""
        n = len(self.out_of_frame)
        return np.column_stack(
            [
                np.full(n, self.target_hidden),
                self.out_of_frame,
                self.foreshortening,
                self.hidden_path,
                self.short_path,
            ]
        )


def view_geometry(
    camera: Camera,
    segments: list[Segment],
    goal_position: np.ndarray,
    target: str,
    scene: SceneSpec | None,
    state: TwinState | None,
    relation_axes: list[tuple[np.ndarray, np.ndarray]] | None = None,
    held: str | None = None,
    occluders: Occluders | None = None,
    insets: tuple[Inset, ...] = (),
    traces: dict[int, Trace] | None = None,
) -> ViewGeometry:
    """The geometry of ``camera``'s view of this step. ``relation_axes``: (origin, unit direction) of every axis
    the stage's orientation relation is judged from; ``occluders``: the state's (``Occluders.of(scene, state)``),
    when the caller keeps them for several views; ``insets``: the view's detail insets, planned as the render farm
    plans them (``shared.inset.plan_insets``), in each of which an endpoint's neighbours lie ``zoom`` times farther
    apart and a path is drawn ``zoom`` times longer; ``traces``: the candidates' paths as ``camera`` projects them, when the
    caller has them (``shared.inset.Trace``)."""
    ends = np.array([s.waypoints[-1] for s in segments])
    pixels, depth = camera.project(ends)
    inside = (
        (depth > 0.05)
        & (pixels[:, 0] >= 0)
        & (pixels[:, 0] < camera.width)
        & (pixels[:, 1] >= 0)
        & (pixels[:, 1] < camera.height)
    )
    if len(ends) > 1:
        gaps = np.linalg.norm(pixels[:, None, :] - pixels[None, :, :], axis=2)
        np.fill_diagonal(gaps, np.inf)
        separation, nearest = gaps.min(axis=1), gaps.argmin(axis=1)
    else:
        separation, nearest = np.full(len(ends), np.inf), np.zeros(len(ends), dtype=int)
    traces = traces or {s.id: Trace.of(camera, s.waypoints) for s in segments}
    # Every path in the whole view and in each inset's source box, in one pass (``shared.inset.drawn_in``).
    boxes = np.array(
        [(0.0, 0.0, float(camera.width), float(camera.height))] + [i.source for i in insets], float
    )
    lengths, ends_in = drawn_in(
        [traces[s.id] for s in segments], boxes, np.array([1.0] + [i.zoom for i in insets], dtype=np.float64)
    )
    drawn = lengths[0]
    gaps_seen = separation
    for k, inset in enumerate(insets, start=1):
        in_inset = ends_in[k]
        drawn = np.where(in_inset, np.maximum(drawn, lengths[k]), drawn)
        gaps_seen = np.where(in_inset, np.maximum(gaps_seen, separation * inset.zoom), gaps_seen)
    separation = gaps_seen
    measured = np.array([path_length(s.waypoints) >= 1e-3 for s in segments], dtype=bool)
    seen = foreshortened_many(
        camera, np.array([s.waypoints[0] for s in segments]).reshape(-1, 3), ends.reshape(-1, 3)
    )
    shortening = np.where(measured, 1.0 - seen, 0.0)
    goal_pixels, goal_depth = camera.project(np.asarray(goal_position)[None, :])
    u, v = goal_pixels[0]
    goal_in = 1.0 if goal_depth[0] > 0.05 and 0 <= u < camera.width and 0 <= v < camera.height else 0.0
    occlusion, path_hidden = 0.0, np.zeros(len(segments))
    if scene is not None and state is not None:
        eye = np.asarray(camera.spec.eye, dtype=np.float64)
        occluders = occluders or Occluders.of(scene, state)
        occlusion = target_occlusion(eye, scene, state, target, occluders)
        points = np.array(
            [
                s.waypoints[min(len(s.waypoints) - 1, round(f * (len(s.waypoints) - 1)))]
                for s in segments
                for f in PATH_SAMPLES
            ]
        )
        # What the candidates carry moves with them, and a grasp's path ends inside its target: neither hides it.
        exclude = {target} | ({held} if held else set())
        path_hidden = (
            occluders.hidden(eye, points, exclude).reshape(len(segments), len(PATH_SAMPLES)).mean(axis=1)
        )
    visible = 1.0
    for origin, direction in relation_axes or []:
        visible = min(visible, foreshortened(camera, origin, origin + AXIS_LENGTH * direction))
    return ViewGeometry(
        separation_px=separation,
        nearest=nearest,
        out_of_frame=(~inside).astype(float),
        foreshortening=shortening,
        measured=measured,
        hidden_path=path_hidden,
        drawn_px=drawn,
        short_path=np.clip(1.0 - drawn / READABLE_PATH_PX, 0.0, 1.0),
        target_hidden=1.0 - goal_in * (1.0 - occlusion),
        occlusion=occlusion,
        goal_in_frame=goal_in,
        axes_visible=visible,
        inset_zooms=tuple(inset.zoom for inset in insets),
    )


def relation_axes(
    task: TaskSpec, stage: int, scene: SceneSpec, state: TwinState
) -> list[tuple[np.ndarray, np.ndarray]] | None:
    """The axes a view must show face-on for the stage's relation to be read (None when it asks none).

    align (a turn about the vertical): the held object's and the reference's horizontal x and y axes; tilt (tipping
    toward the reference): the object's upright axis and the horizontal direction to the reference, the plane the
    tilt happens in.
    """
    spec = task.stages[stage]
    if spec.relation is None or spec.target is None:
        return None
    position, orientation = body_pose(scene, state, spec.object)
    ref_position, ref_orientation = body_pose(scene, state, spec.target)
    if spec.relation == "tilt":
        toward = np.array([*(ref_position[:2] - position[:2]), 0.0])
        norm = float(np.linalg.norm(toward))
        toward = toward / norm if norm > 1e-6 else np.array([1.0, 0.0, 0.0])
        return [(position, np.array([0.0, 0.0, 1.0])), (position, toward)]
    axes = []
    for origin, turn in ((position, orientation), (ref_position, ref_orientation)):
        frame = quat_to_matrix(turn)
        axes.extend((origin, frame[:, k]) for k in (0, 1))
    return axes


def sensitivities(config: OracleEvaluatorConfig) -> np.ndarray:
    """(4 criteria, 5 factors): each criterion's noise growth per unit of each factor."""
    model = config.perception
    return np.array([[getattr(getattr(model, criterion), f) for f in FACTORS] for criterion in CRITERIA])


def spreads(config: OracleEvaluatorConfig, geometry: ViewGeometry) -> np.ndarray:
    """(n, 4): the noise (score points) of each candidate's perceived criteria in this view."""
    return config.noise * (1.0 + geometry.factors() @ sensitivities(config).T)


def _seed(text: str) -> int:
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")


@lru_cache(maxsize=512)
def _field(key: str, length: float, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Frequencies (width, F, 3) and phases (width, F) of ``width`` independent fields named ``key``."""
    rng = np.random.default_rng(_seed(key))
    omega = rng.normal(0.0, 1.0 / length, (width, FIELD_FEATURES, 3))
    phase = rng.uniform(0.0, 2 * math.pi, (width, FIELD_FEATURES))
    return omega, phase


def smooth_normals(key: str, points: np.ndarray, length: float, width: int) -> np.ndarray:
    """(n, width) values of ``width`` smooth Gaussian random fields named ``key`` at ``points`` (n, 3), metres.

    Random Fourier features of the squared-exponential kernel: each field is sqrt(2/F) sum_i cos(w_i . x + b_i) with
    w_i ~ N(0, I / length^2) and b_i uniform, so every value is (nearly) standard normal and two points d apart
    correlate by exp(-d^2 / (2 length^2)): 0.61 at one length, 0.14 at two. A function of ``key`` and the point.
    """
    omega, phase = _field(key, float(length), width)
    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    angles = np.einsum("nd,wfd->nwf", points, omega) + phase[None, :, :]
    return math.sqrt(2.0 / FIELD_FEATURES) * np.cos(angles).sum(axis=2)


@dataclass(frozen=True)
class NoiseSource:
    """The standard normals of one question about one view: smooth over the scene, fresh, or a mix.

    ``key`` names the fields (evaluator seed, episode, stage, view); ``rng`` is the question's fresh stream. Fresh
    normals are drawn on every call whatever the settings, so the stream does not depend on them.
    """

    key: str
    correlation_m: float
    fresh: float
    rng: np.random.Generator

    def normals(self, channel: str, points: np.ndarray, width: int) -> np.ndarray:
        """(n, width) standard normals for the ``n`` points (a criterion's channel per column)."""
        points = np.atleast_2d(np.asarray(points, dtype=np.float64))
        drawn = self.rng.normal(0.0, 1.0, (len(points), width))
        if self.correlation_m <= 0 or len(points) == 0:
            return drawn
        smooth = smooth_normals(f"{self.key}|{channel}", points, self.correlation_m, width)
        return math.sqrt(1.0 - self.fresh) * smooth + math.sqrt(self.fresh) * drawn


def noise_source(config: OracleEvaluatorConfig, episode: str, view: int, question: str) -> NoiseSource:
    """The noise of one view's answer. ``episode``: what the fields are seeded by (task, reset seed, stage: the
    same for every variant of a seed, common random numbers); ``question``: what makes a fresh draw new (the step
    and the kind of prompt)."""
    key = f"{config.seed}|{episode}|{view}"
    return NoiseSource(
        key=key,
        correlation_m=config.correlation_m,
        fresh=config.fresh,
        rng=np.random.default_rng(_seed(f"{key}|{question}")),
    )


def perceive_scores(
    truth: np.ndarray,
    geometry: ViewGeometry,
    config: OracleEvaluatorConfig,
    noise: NoiseSource,
    endpoints: np.ndarray,
) -> np.ndarray:
    """(n, 4) perceived criteria (unrounded, within 1-10) of the candidates whose true scores are ``truth`` and
    whose paths end at ``endpoints`` (n, 3)."""
    seen = truth.astype(np.float64).copy()
    scale = config.perception.confusion_px
    if scale > 0 and len(truth) > 1 and config.noise > 0:  # noise 0: the oracle sees the truth exactly
        # A candidate whose endpoint lies on another's in the image is seen partly as that one.
        mix = 0.5 * np.exp(-geometry.separation_px / scale)
        seen = (1.0 - mix)[:, None] * truth + mix[:, None] * truth[geometry.nearest]
    sigma = spreads(config, geometry)
    return np.clip(seen + noise.normals("criteria", endpoints, len(CRITERIA)) * sigma, 1.0, 10.0)


def perceive_clarity(
    clarity: float, config: OracleEvaluatorConfig, noise: NoiseSource, tcp: np.ndarray
) -> float:
    """The view's clarity q as answered (unrounded, within 0-10): the geometry's q with half the score noise."""
    error = float(noise.normals("clarity", tcp, 1)[0, 0])
    return float(np.clip(clarity + 0.5 * config.noise * error, 0.0, 10.0))


def perceive_relation(
    truth: OrientationRelation,
    visibility: float,
    config: OracleEvaluatorConfig,
    noise: NoiseSource,
    tcp: np.ndarray,
) -> OrientationRelation:
    """The relation as a view of this ``visibility`` of the relevant axes shows it."""
    model = config.perception
    z = noise.normals("relation", tcp, 3)[0]
    draw = 0.5 * (1.0 + math.erf(float(z[0]) / math.sqrt(2.0)))  # uniform on 0..1
    sign, error = (1.0 if z[1] >= 0 else -1.0), float(z[2])
    blur = 1.0 - float(np.clip(visibility, 0.0, 1.0))
    if truth.kind == "tilt":
        angle = float(truth.tilt_deg or 0.0) + error * model.tilt_error_deg * blur
        return OrientationRelation(kind="tilt", tilt_deg=round(float(np.clip(angle, 0.0, 180.0))))
    if draw < model.relation_error * blur and truth.target_axis is not None:
        # A quarter turn off: the axis seen edge-on is mistaken for its neighbour.
        angle = (AXIS_ANGLE_DEG[truth.target_axis] + 90.0 * sign) % 360.0
        axis = next(a for a, value in AXIS_ANGLE_DEG.items() if value == angle)
        return OrientationRelation(kind="align", object_axis=truth.object_axis, target_axis=axis)  # type: ignore[arg-type]
    return truth
