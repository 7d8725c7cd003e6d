"""The oracle evaluator: answers the VLM's structured questions from privileged twin state. It is not a VLM.

It reads the true scene, the committed state and the task's declared stage goals, and answers in exactly the
response schema a VLM answers in (``AssessReply``), so fusion cannot tell the difference except by the provider name:

- safety: clearance of the path, and of the pads and the held body along it (grown by a few millimetres for the
  world's pose errors), from every body other than the intended target, relative to how close the stage goal
  itself must come to that body; a path that comes no closer to a body than it started is clear of it;
- task alignment: progress of the endpoint toward the current stage goal, measured by the cost to go
  (``services.evaluator.costmap``): the length of the shortest path the tool, with what it holds, can really take
  to the goal, over what it can clear (a drawer's walls, a bin's rim) and around what it cannot (a maze's walls
  under the carried turtle's lift limit), plus the approach funnel (stay above the goal until horizontally close);
  a held link's goal lies along its rail;
- efficiency: path directness (cost-to-go progress per metre travelled);
- physical plausibility: reachability and joint margins at the endpoint; no finger pad touching the body a grasp
  reaches for on the way (the twin tolerates a few millimetres of such contact, the world gets pushed);
- view clarity q: projected separation of the candidates' endpoints, how many are in frame, foreshortening of the
  paths, whether the goal is in frame.

A seeded perception model adds Gaussian noise whose spread grows as a view's clarity falls (and is larger for the
holistic prompt), so that view selection and multi-view fusion matter as they do with a real VLM. The signals
(gripper, stage transition, completion) are judged for the candidate the oracle itself scores best.
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from services.evaluator.config import OracleEvaluatorConfig
from services.evaluator.costmap import (
    CostToGo,
    Prism,
    ToolClearance,
    body_prisms,
    gripper_prisms,
    pads_clear,
    scene_clearance,
    scene_cost,
)
from services.evaluator.signals import RELEASE_BELOW, predict_signals
from shared import tasks
from shared.cameras import Camera, ViewSpec
from shared.geometry import densify, path_length, quat_to_matrix
from shared.messages import (
    PAPER_WEIGHTS,
    AssessReply,
    AssessRequest,
    BodySpec,
    CandidateScores,
    SceneSpec,
    Segment,
    Signals,
    TwinState,
    ViewAssessment,
)
from shared.sim import cell, ur5e
from shared.sim.shapes import half_height, signed_distance

TEMPLATE_VERSION = "oracle-v3"  # v3: cost to go around obstacles, tool clearance, pad contact
DEFAULT_WEIGHTS = np.array(PAPER_WEIGHTS)  # the oracle weighs its own best candidate as the paper does
NOISE_GROWTH = 2.0  # a view of clarity 0 perceives with (1 + NOISE_GROWTH) times the noise of a perfect one
RAY_STEP = 0.01  # metres between occlusion samples along a line of sight
ARM_RADIUS = 0.045  # the UR5e links as capsules between DH frame origins
GRIPPER_RADIUS = 0.035
TOOL_MARGIN = 0.005  # metres the pads and a held body are grown by for safety: the world differs by a few mm
PLACE_BAND_ABOVE = (
    0.01  # metres above a placement's goal within which only the horizontal offset is left to go
)
PAD_CONTACT_FACTOR = 0.3  # plausibility left to a motion whose pad touches the grasp target
CLOSE_ABOVE = 0.02  # metres above a movable body within which sideways travel counts against safety
SIDEWAYS_SCALE = 0.02  # metres of such travel that bring the tool-clearance factor to 0


@dataclass(frozen=True)
class ViewClarity:
    """The geometry of one view for this step, each part in 0..1 (1 = best)."""

    separation: float  # median projected gap between neighbouring candidate endpoints, / 40 px
    in_frame: float  # share of endpoints inside the image
    foreshortening: float  # median projected / true path length
    goal_in_frame: float  # 1 when the stage goal projects inside the image
    occlusion: float  # share of the stage target's sample points hidden behind bodies or the arm

    @property
    def q(self) -> float:
        """View clarity q on 0..10: what the oracle answers, and what its perception noise follows."""
        visible = self.goal_in_frame * (1.0 - self.occlusion)
        return 10.0 * (
            0.4 * self.separation + 0.2 * self.in_frame + 0.2 * self.foreshortening + 0.2 * visible
        )


def _distances(
    body: BodySpec, position: np.ndarray, orientation: np.ndarray, points: np.ndarray
) -> np.ndarray:
    """``shared.sim.shapes.signed_distance`` for many points at once (negative inside)."""
    local = (points - position) @ quat_to_matrix(orientation)
    if body.shape == "box":
        q = np.abs(local) - np.asarray(body.size) / 2
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        return outside + np.minimum(q.max(axis=1), 0.0)
    if body.shape == "cylinder":
        radius, height = body.size
        dr = np.hypot(local[:, 0], local[:, 1]) - radius
        dz = np.abs(local[:, 2]) - height / 2
        return np.hypot(np.maximum(dr, 0.0), np.maximum(dz, 0.0)) + np.minimum(np.maximum(dr, dz), 0.0)
    return np.linalg.norm(local, axis=1) - body.size[0]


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


def _target_points(body: BodySpec, position: np.ndarray, orientation: np.ndarray) -> np.ndarray:
    """The target's top face: its centre and four points toward its rim (what a camera above must see)."""
    top = half_height(body)
    if body.shape == "box":
        hx, hy = 0.35 * body.size[0], 0.35 * body.size[1]
    else:
        hx = hy = 0.35 * body.size[0]
    local = np.array([[0, 0, top], [hx, hy, top], [-hx, hy, top], [hx, -hy, top], [-hx, -hy, top]])
    return position + local @ quat_to_matrix(orientation).T


def target_occlusion(eye: np.ndarray, scene: SceneSpec, state: TwinState, target: str) -> float:
    """Share of the target's sample points whose line of sight from ``eye`` passes through another body or the
    arm (a geometric stand-in for what the renderer's depth test would hide)."""
    poses = {b.name: (np.array(b.position), np.array(b.orientation)) for b in state.bodies}
    spec = next((b for b in scene.bodies if b.name == target), None)
    if spec is None:
        return 0.0
    position, orientation = poses.get(target, (np.array(spec.pose.position), np.array(spec.pose.orientation)))
    points = _target_points(spec, position, orientation)
    capsules = arm_capsules(state.joints)
    hidden = 0
    for point in points:
        length = float(np.linalg.norm(point - eye))
        count = max(2, int(length / RAY_STEP))
        # Stop short of the target so that its own surface and what touches it do not count.
        t = np.linspace(0.0, max(0.0, 1.0 - 0.015 / max(length, 1e-6)), count)
        samples = eye + t[:, None] * (point - eye)
        blocked = False
        for body in scene.bodies:
            if body.name == target:
                continue
            where, turn = poses.get(
                body.name, (np.array(body.pose.position), np.array(body.pose.orientation))
            )
            if np.any(_distances(body, where, turn, samples) < 0.0):
                blocked = True
                break
        if not blocked:
            blocked = any(np.any(_capsule_distances(a, b, samples) < r) for a, b, r in capsules)
        hidden += blocked
    return hidden / len(points)


def funnel_penalty(point: np.ndarray, goal: np.ndarray, approach_height: float) -> float:
    """Extra cost of being low while still horizontally away from ``goal``: approach it from above."""
    horizontal = float(np.linalg.norm(point[:2] - goal[:2]))
    required = min(approach_height, 1.5 * horizontal)
    return 2.0 * max(0.0, required - float(point[2] - goal[2]))


def approach_potential(point: np.ndarray, goal: np.ndarray, approach_height: float) -> float:
    """Distance to ``goal`` along a funnel: until horizontally close, staying ``approach_height`` above it is free."""
    horizontal = float(np.linalg.norm(point[:2] - goal[:2]))
    rise = float(point[2] - goal[2])
    return horizontal + abs(rise) + funnel_penalty(point, goal, approach_height)


@dataclass(frozen=True)
class Progress:
    """What the oracle measures a stage's progress by: the cost to go to its goal (straight when ``cost`` is None)."""

    goal: np.ndarray
    approach_height: float
    cost: CostToGo | None = None
    # The TCP heights from which the stage's release works (the body drops onto its support): inside the band only
    # the horizontal offset is left to go, so the most precise candidate in it is the best one. None: a point goal.
    band: tuple[float, float] | None = None

    def __call__(self, point: np.ndarray) -> float:
        goal_z = None if self.band is None else float(np.clip(point[2], *self.band))
        if self.cost is None:
            goal = self.goal if goal_z is None else np.array([*self.goal[:2], goal_z])
            return approach_potential(point, goal, self.approach_height)
        return self.cost.cost(point, goal_z) + funnel_penalty(point, self.goal, self.approach_height)


def stage_progress(
    task: tasks.TaskSpec,
    stage: int,
    scene: SceneSpec,
    state: TwinState,
    goal: tasks.StageGoal,
    around_obstacles: bool = True,
) -> Progress:
    """The stage's progress measure. Privileged: it reads every body's true pose and shape.

    The tool is the gripper's finger pads and palm with what it holds; everything else is in the way, the body a
    grasp stage reaches for included: the pads must come down beside it, not onto it (its goal cell is left free:
    the last move closes the jaw around it). A pulled link moves only along its rail, where the straight distance
    is the cost to go. A held body with a lift limit adds a ceiling.
    """
    spec = task.stages[stage]
    held = state.attached
    band = None
    if spec.kind in ("place", "place_into", "navigate") and held == spec.object:
        z = float(goal.final_tcp[2])
        # Up to 1 cm above the goal: the signals allow a release from 3 cm, but a body dropped that far bounces
        # (a tape roll released 5 mm off-centre from 3 cm ended 8 mm off in the twin itself).
        band = (z - RELEASE_BELOW, z + PLACE_BAND_ABOVE)
    if not around_obstacles or spec.kind == "pull" or (held is not None and _is_link(scene, held)):
        return Progress(goal.final_tcp, goal.approach_height, band=band)
    ceiling = None
    if goal.max_lift is not None and goal.rest_height is not None and held is not None and held == goal.held:
        lifted = float(state.body(held).position[2]) - goal.rest_height
        ceiling = float(state.tcp.position[2]) + goal.max_lift - lifted
    cost = scene_cost(scene, state, goal.final_tcp, held, ceiling)
    return Progress(goal.final_tcp, goal.approach_height, cost, band)


def _pads_touch(segment: Segment, body: list[Prism], opening: float) -> bool:
    """Whether a finger pad overlaps ``body`` at the end, or on the way (sampled, turning included) when it did
    not at the start: getting the pads off the body is not held against a motion, landing them on it is."""

    def touching(index: int) -> bool:
        pads = gripper_prisms(segment.waypoints[index], segment.orientations[index], opening)[:2]
        return not pads_clear(pads, body, slack=0.001)

    last = len(segment.waypoints) - 1
    if touching(last):
        return True
    if touching(0):
        return False
    step = max(1, last // 6)
    return any(touching(index) for index in range(step, last, step))


def _is_link(scene: SceneSpec, name: str) -> bool:
    return any(b.name == name and b.joint is not None for b in scene.bodies)


class Oracle:
    """Scores for one request; stateless apart from its configuration."""

    def __init__(
        self, config: OracleEvaluatorConfig, views: dict[int, ViewSpec], width: int, height: int
    ) -> None:
        self.config = config
        self.views = views
        self.width = width
        self.height = height
        self.kin = ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
        # One decision step asks the same candidates about the same state once per view (8 ranking prompts and the
        # assessment): the true scores do not depend on the view, so they are computed once per step.
        self._truth: OrderedDict[bytes, tuple[dict[int, np.ndarray], tasks.StageGoal]] = OrderedDict()
        self._truth_lock = threading.Lock()

    # -------------------------------------------------------------------------------------- true scores
    def true_scores(
        self, task: tasks.TaskSpec, scene: SceneSpec, state: TwinState, stage: int, segments: list[Segment]
    ) -> tuple[dict[int, np.ndarray], tasks.StageGoal]:
        digest = hashlib.sha256(f"{task.name}|{state.scene_id}|{state.version}|{stage}".encode())
        for segment in segments:
            digest.update(segment.id.to_bytes(4, "little"))
            digest.update(np.ascontiguousarray(segment.waypoints).tobytes())
            digest.update(np.ascontiguousarray(segment.orientations).tobytes())
        key = digest.digest()
        with self._truth_lock:  # requests of one step arrive together, on worker threads: compute once
            if key not in self._truth:
                self._truth[key] = self._compute_truth(task, scene, state, stage, segments)
                while len(self._truth) > 16:
                    self._truth.popitem(last=False)
            return self._truth[key]

    def _compute_truth(
        self, task: tasks.TaskSpec, scene: SceneSpec, state: TwinState, stage: int, segments: list[Segment]
    ) -> tuple[dict[int, np.ndarray], tasks.StageGoal]:
        goal = tasks.stage_goal(task, stage, scene, state)
        poses = {b.name: (np.array(b.position), np.array(b.orientation)) for b in state.bodies}
        obstacles = [b for b in scene.bodies if b.name not in (goal.target, state.attached)]
        progress = stage_progress(
            task, stage, scene, state, goal, around_obstacles=self.config.progress == "cost_to_go"
        )
        clearance = None
        if state.attached is None or not _is_link(scene, state.attached):
            # Only movable bodies: fixtures are where the twin has them in the world too, and the filter's exact
            # contact check is enough for them.
            near = [b.name for b in obstacles if b.mass > 0]
            clearance = scene_clearance(scene, state, near, state.attached, TOOL_MARGIN)
        # A grasp's target may be touched by the closing jaw only: pads that brush it on the way (a rim under a
        # turning pad, within the twin's penetration tolerance) push it in the world.
        spec = task.stages[stage]
        reached = (
            body_prisms(tasks.body_spec(scene, spec.object), *tasks.body_pose(scene, state, spec.object))
            if spec.kind == "grasp" and state.attached is None
            else None
        )
        q_now = np.array(state.joints)
        scores = {}
        for segment in segments:
            before, after = progress(segment.waypoints[0]), progress(segment.waypoints[-1])
            scores[segment.id] = np.array(
                [
                    self._safety(segment, goal, obstacles, poses, clearance),
                    self._alignment(before, after),
                    self._efficiency(segment, before, after),
                    self._plausibility(segment, q_now, reached, state.opening),
                ]
            )
        return scores, goal

    def _safety(
        self,
        segment: Segment,
        goal: tasks.StageGoal,
        obstacles: list[BodySpec],
        poses: dict[str, tuple[np.ndarray, np.ndarray]],
        clearance: ToolClearance | None = None,
    ) -> float:
        points = densify(segment.waypoints, 0.01)
        worst = 1.0 if clearance is None else self._tool_clearance(points, goal, clearance)
        for body in obstacles:
            # Movable bodies are where the state says; fixtures never move from their scene pose.
            position, orientation = poses.get(
                body.name, (np.array(body.pose.position), np.array(body.pose.orientation))
            )
            needed = signed_distance(body, position, orientation, goal.tcp_position)
            threshold = float(np.clip(needed, 0.01, 0.06))
            closest = min(
                signed_distance(body, position, orientation, p) for p in points[:: max(1, len(points) // 25)]
            )
            closest = min(closest, signed_distance(body, position, orientation, points[-1]))
            start = signed_distance(body, position, orientation, points[0])
            if closest >= min(start, threshold) - 0.001:
                continue  # no closer than it started (backing out of a cup, up from a released ring)
            worst = min(worst, float(np.clip(closest / threshold, 0.0, 1.0)))
        return 1.0 + 9.0 * worst

    @staticmethod
    def _tool_clearance(points: np.ndarray, goal: tasks.StageGoal, clearance: ToolClearance) -> float:
        """0..1: how little the pads and the held body travel sideways while close above a movable body.

        Close means less than 2 cm above it, or less than the stage goal itself needs (at least 5 mm), with the
        tool grown by the world's few millimetres of pose error: a pad sliding over a just-released tape roll
        drags it off its stack in the world although the twin's contact check passes. Moving straight up and away
        travels no distance sideways and is fine.
        """
        worst = 1.0
        for name in clearance.bodies:
            heights = clearance.clearance(name, points)
            if not np.isfinite(heights).any():
                continue  # the tool never passes over it
            needed = float(clearance.clearance(name, goal.final_tcp[None, :])[0])
            threshold = float(np.clip(needed, 0.005, CLOSE_ABOVE))
            close = np.minimum(heights[:-1], heights[1:]) < threshold
            sideways = np.linalg.norm(np.diff(points[:, :2], axis=0), axis=1)
            travelled = float(sideways[close].sum())
            worst = min(worst, float(np.clip(1.0 - travelled / SIDEWAYS_SCALE, 0.0, 1.0)))
        return worst

    @staticmethod
    def _alignment(before: float, after: float) -> float:
        """4 for no progress, 10 for reaching the goal; moving away costs half as much per unit as progress earns."""
        progress = (before - after) / max(before, 0.02)
        value = 4.0 + 6.0 * progress if progress >= 0 else 4.0 + 3.0 * progress
        return float(np.clip(value, 1.0, 10.0))

    @staticmethod
    def _efficiency(segment: Segment, before: float, after: float) -> float:
        """Cost-to-go progress per metre travelled: 10 straight along the shortest path, 1 straight back."""
        length = path_length(segment.waypoints)
        if length < 1e-4:
            return 1.0
        directness = (before - after) / length
        return float(1.0 + 9.0 * np.clip((directness + 1.0) / 2.0, 0.0, 1.0))

    def _plausibility(
        self,
        segment: Segment,
        q_now: np.ndarray,
        reached: list[Prism] | None = None,
        opening: float = ur5e.MAX_OPENING,
    ) -> float:
        """Reachability and joint margins at the endpoint; a pad that touches the grasp target on the way (or at
        the end) makes the motion implausible: the jaw is meant to close around it, not to land on it."""
        q = self.kin.ik(segment.waypoints[-1], segment.orientations[-1], q_now)
        if q is None:
            return 1.0
        margin = float(np.min(np.minimum(q - ur5e.JOINT_LOWER, ur5e.JOINT_UPPER - q)))
        wrist = abs(math.sin(q[4]))  # wrist singularity when q5 -> 0
        factor = float(np.clip(margin / 0.8, 0.0, 1.0) * np.clip(wrist / 0.3, 0.0, 1.0))
        if reached is not None and _pads_touch(segment, reached, opening):
            factor *= PAD_CONTACT_FACTOR
        return 1.0 + 9.0 * factor

    # ------------------------------------------------------------------------------------------ clarity
    def view_clarity(
        self,
        view: int,
        segments: list[Segment],
        goal: tasks.StageGoal,
        scene: SceneSpec | None = None,
        state: TwinState | None = None,
    ) -> ViewClarity:
        """How well ``view`` shows this step: the geometry behind q and behind the perception noise."""
        spec = self.views[view]
        camera = Camera(spec, self.width, self.height)
        ends = np.array([s.waypoints[-1] for s in segments])
        pixels, depth = camera.project(ends)
        inside = (
            (depth > 0.05)
            & (pixels[:, 0] >= 0)
            & (pixels[:, 0] < self.width)
            & (pixels[:, 1] >= 0)
            & (pixels[:, 1] < self.height)
        )
        in_frame = float(np.mean(inside))
        if len(ends) > 1:
            gaps = np.linalg.norm(pixels[:, None, :] - pixels[None, :, :], axis=2)
            np.fill_diagonal(gaps, np.inf)
            separation = float(np.clip(np.median(gaps.min(axis=1)) / 40.0, 0.0, 1.0))
        else:
            separation = 1.0
        ratios = []
        for segment in segments:
            length = path_length(segment.waypoints)
            if length < 1e-3:
                continue
            projected, z = camera.project(segment.waypoints[[0, -1]])
            if np.any(z <= 0.05):
                ratios.append(0.0)
                continue
            focal = self.height / (2 * math.tan(math.radians(spec.fov_deg) / 2))
            ratios.append(
                float(np.linalg.norm(projected[1] - projected[0]) / (focal * length / float(np.mean(z))))
            )
        foreshortening = float(np.clip(np.median(ratios), 0.0, 1.0)) if ratios else 0.5
        goal_pixels, goal_depth = camera.project(goal.tcp_position[None, :])
        u, v = goal_pixels[0]
        goal_in_frame = 1.0 if goal_depth[0] > 0.05 and 0 <= u < self.width and 0 <= v < self.height else 0.0
        occlusion = (
            target_occlusion(np.array(spec.eye), scene, state, goal.target)
            if scene is not None and state is not None
            else 0.0
        )
        return ViewClarity(separation, in_frame, foreshortening, goal_in_frame, occlusion)

    def clarity(
        self,
        view: int,
        segments: list[Segment],
        goal: tasks.StageGoal,
        scene: SceneSpec | None = None,
        state: TwinState | None = None,
    ) -> float:
        return self.view_clarity(view, segments, goal, scene, state).q

    def spread(self, clarity: float, prompt: str) -> float:
        """Standard deviation (score points) of the perceived scores in a view of this clarity."""
        spread = self.config.noise * (1.0 + NOISE_GROWTH * (1.0 - clarity / 10.0))
        return spread * self.config.holistic_factor if prompt == "holistic" else spread

    # ---------------------------------------------------------------------------------------- answering
    def _rng(self, request: AssessRequest, view: int) -> np.random.Generator:
        # Seeded by what the question is, not by the episode's random id: the same task, seed and step draw the
        # same perception noise in every run, so benchmarks and replays are reproducible (and variants of one seed
        # share their noise draws, which makes their comparison fairer).
        text = (
            f"{self.config.seed}|{request.task.task}|{request.seed}|{request.step}|{request.task.stage.index}|"
            f"{view}|{request.kind}|{request.prompt}"
        )
        return np.random.default_rng(int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little"))

    def assess(
        self, request: AssessRequest, task: tasks.TaskSpec, scene: SceneSpec, state: TwinState
    ) -> AssessReply:
        truth, goal = self.true_scores(task, scene, state, request.task.stage.index, request.segments)
        # The stage's orientation relationship, when the question asks for it: what the task file says is right
        # (privileged), as seen in each view.
        relation = (
            tasks.true_relation(task, request.task.stage.index, scene, state)
            if request.task.stage.relation is not None
            else None
        )
        ids = [s.id for s in request.segments]
        answers = []
        perceived_total = {cid: np.zeros(4) for cid in ids}
        for view in request.views:
            rng = self._rng(request, view)
            clarity = self.clarity(view, request.segments, goal, scene, state)
            spread = self.spread(clarity, request.prompt)
            scores = []
            for cid in ids:
                noisy = truth[cid] + rng.normal(0.0, spread, 4) if spread > 0 else truth[cid].copy()
                if request.prompt == "holistic":
                    holistic = float(DEFAULT_WEIGHTS @ truth[cid]) + (
                        rng.normal(0.0, spread) if spread > 0 else 0.0
                    )
                    noisy = np.full(4, holistic)
                noisy = np.clip(np.round(noisy, 1), 1.0, 10.0)
                perceived_total[cid] += noisy
                scores.append(
                    CandidateScores(
                        id=cid,
                        safety=noisy[0],
                        alignment=noisy[1],
                        efficiency=noisy[2],
                        plausibility=noisy[3],
                    )
                )
            answered_clarity = clarity + (
                rng.normal(0.0, 0.5 * self.config.noise) if self.config.noise > 0 else 0.0
            )
            picks = (
                sorted(ids, key=lambda c: -float(DEFAULT_WEIGHTS @ perceived_total[c]))[:3]
                if request.prompt == "pivot"
                else []
            )
            answers.append(
                ViewAssessment(
                    view=view,
                    valid=True,
                    clarity=float(np.clip(round(answered_clarity, 1), 0.0, 10.0)),
                    scores=scores,
                    picks=picks,
                    relation=relation,
                )
            )
        best = max(ids, key=lambda c: float(DEFAULT_WEIGHTS @ perceived_total[c]))
        signals = self.signals(
            task,
            scene,
            state,
            request.task.stage.index,
            goal,
            next(s for s in request.segments if s.id == best),
        )
        return AssessReply(
            evaluator=self.config.name,
            provider="oracle",
            kind=request.kind,
            views=answers,
            signals=signals,
            latency_ms=0.0,
            template_version=TEMPLATE_VERSION,
        )

    def signals(
        self,
        task: tasks.TaskSpec,
        scene: SceneSpec,
        state: TwinState,
        stage: int,
        goal: tasks.StageGoal,
        best: Segment,
    ) -> Signals:
        """Gripper, stage transition and completion, judged for the best candidate's endpoint.

        What would happen there is the task's own semantics (``services.evaluator.signals``); the oracle only
        decides which candidate it judges.
        """
        predicted = predict_signals(
            task, stage, scene, state, goal, best.waypoints[-1], best.orientations[-1]
        )
        return Signals(
            gripper=predicted.gripper,
            stage_transition=predicted.stage_transition,
            task_complete=predicted.task_complete,
        )
