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

A seeded perception model (``services.evaluator.perception``) makes what each view answers follow what that view
shows: per candidate and criterion, noise that grows with the target's occlusion, the endpoint out of frame, the
path's foreshortening and its hidden share; neighbours that project onto each other are confused; the orientation
relation is misread where the view shows the relevant axes edge-on. No parameter of it depends on the variant or the
prompt. Its errors are a deterministic function of what is seen (a smooth field over the scene, seeded per episode,
``correlation_m``), as a VLM at temperature 0 answers the same view of the same scene alike, with an optional fresh
share (``fresh``). The signals (gripper, stage transition, completion) are judged for the candidate the oracle itself
perceives best.

Every answer is one a VLM could give under the same schema: criterion scores are integers 1-10 and view clarity an
integer 0-10, rounded after perception, noise 0 included (``answered_scores``, ``answered_clarity``).
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from services.evaluator.completion import lost_precondition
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
from services.evaluator.perception import (
    NoiseSource,
    Occluders,
    ViewGeometry,
    noise_source,
    perceive_clarity,
    perceive_relation,
    perceive_scores,
    relation_axes,
    view_geometry,
)
from services.evaluator.signals import RELEASE_BELOW, predict_signals
from shared import framing, tasks
from shared.cameras import Camera, ViewSpec
from shared.geometry import densify, path_length
from shared.inset import PATH_SPACING, InsetSpec, Trace, plan_insets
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
from shared.settings.evaluator import OracleEvaluatorConfig
from shared.sim import cell, ur5e
from shared.sim.shapes import signed_distances

# v6: every detail inset of a view ([render.inset] count); v5: the farm's framed views and detail inset, short paths;
# v4: integer answers, temperature-0 perception (v3: cost to go, tool clearance)
TEMPLATE_VERSION = "oracle-v6"
DEFAULT_WEIGHTS = np.array(PAPER_WEIGHTS)  # the oracle weighs its own best candidate as the paper does
TOOL_MARGIN = 0.005  # metres the pads and a held body are grown by for safety: the world differs by a few mm
PLACE_BAND_ABOVE = (
    0.01  # metres above a placement's goal within which only the horizontal offset is left to go
)
PAD_CONTACT_FACTOR = 0.3  # plausibility left to a motion whose pad touches the grasp target
CLOSE_ABOVE = 0.02  # metres above a movable body within which sideways travel counts against safety
SIDEWAYS_SCALE = 0.02  # metres of such travel that bring the tool-clearance factor to 0


@dataclass(frozen=True)
class ViewClarity:
    """The geometry of one view for this step, summarised, each part in 0..1 (1 = best)."""

    separation: float  # median projected gap between neighbouring candidate endpoints, / 40 px
    in_frame: float  # share of endpoints inside the image
    foreshortening: float  # median projected / true path length
    goal_in_frame: float  # 1 when the stage goal projects inside the image
    occlusion: float  # share of the stage target's sample points hidden behind bodies or the arm

    @classmethod
    def of(cls, geometry: ViewGeometry) -> ViewClarity:
        measured = geometry.foreshortening[geometry.measured]
        return cls(
            separation=float(np.clip(np.median(geometry.separation_px) / 40.0, 0.0, 1.0)),
            in_frame=float(1.0 - np.mean(geometry.out_of_frame)),
            foreshortening=float(np.clip(np.median(1.0 - measured), 0.0, 1.0)) if len(measured) else 0.5,
            goal_in_frame=geometry.goal_in_frame,
            occlusion=geometry.occlusion,
        )

    @property
    def q(self) -> float:
        """View clarity q on 0..10: what the oracle answers for the view (fusion's α_v follows it)."""
        visible = self.goal_in_frame * (1.0 - self.occlusion)
        return 10.0 * (
            0.4 * self.separation + 0.2 * self.in_frame + 0.2 * self.foreshortening + 0.2 * visible
        )


def answered_scores(perceived: np.ndarray) -> np.ndarray:
    """Criterion scores as the protocol lets them be answered: integers 1-10 (the schema's ``integer``, 1..10)."""
    return np.clip(np.rint(perceived), 1.0, 10.0)


def answered_clarity(perceived: float) -> float:
    """View clarity as answered: an integer 0-10. The schema allows a decimal, but a model asked to rate a view
    from 0 to 10 answers a whole number; the oracle claims no finer judgement than that."""
    return float(np.clip(np.rint(perceived), 0.0, 10.0))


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
    # A stage whose relation turns the held body about the vertical (a turtle turned along the corridor) is measured
    # for the tool as it can be turned, not as it points now: a gap only the turned body fits is still the way.
    turnable = spec.relation == "align" and held == spec.object
    cost = scene_cost(scene, state, goal.final_tcp, held, ceiling, turnable=turnable)
    return Progress(goal.final_tcp, goal.approach_height, cost, band)


def _pads_touch(segment: Segment, body: list[Prism], opening: float) -> bool:
    """Whether a finger pad overlaps ``body`` at the end, or on the way (sampled, turning included) when it did
    not at the start: getting the pads off the body is not held against a motion, landing them on it is."""

    def touching(index: int) -> bool:
        pads = gripper_prisms(segment.waypoints[index], segment.orientations[index], opening, palm=False)
        return not pads_clear(pads, body, slack=0.001)

    last = len(segment.waypoints) - 1
    if touching(last):
        return True
    if touching(0):
        return False
    step = max(1, last // 6)
    return any(touching(index) for index in range(step, last, step))


def _candidate_scores(ids: list[int], rows: np.ndarray) -> list[CandidateScores]:
    """Rows of (safety, alignment, efficiency, plausibility), one per id, as the reply's scores."""
    return [
        CandidateScores(
            id=cid,
            safety=float(row[0]),
            alignment=float(row[1]),
            efficiency=float(row[2]),
            plausibility=float(row[3]),
        )
        for cid, row in zip(ids, rows, strict=True)
    ]


def _is_link(scene: SceneSpec, name: str) -> bool:
    return any(b.name == name and b.joint is not None for b in scene.bodies)


class Oracle:
    """Scores for one request; stateless apart from its configuration."""

    def __init__(
        self,
        config: OracleEvaluatorConfig,
        views: dict[int, ViewSpec],
        width: int,
        height: int,
        inset: InsetSpec | None = None,
    ) -> None:
        self.config = config
        self.views = views
        self.width = width
        self.height = height
        self.inset = inset  # the render farm's detail insets ([render.inset]), None when it draws none
        self.kin = ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
        # One decision step asks the same candidates about the same state once per view (8 ranking prompts and the
        # assessment): the true scores do not depend on the view, so they are computed once per step.
        self._truth: OrderedDict[bytes, tuple[dict[int, np.ndarray], tasks.StageGoal]] = OrderedDict()
        self._truth_lock = threading.Lock()
        self._geometry: OrderedDict[bytes, ViewGeometry] = OrderedDict()
        self._occluder_cache: OrderedDict[bytes, Occluders] = OrderedDict()
        # A step's paths densified once for its eight views.
        self._dense: OrderedDict[bytes, np.ndarray] = OrderedDict()
        self._cameras = framing.FramedCameras()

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
            # One call for the goal, the sampled path, its end and its start.
            sampled = points[:: max(1, len(points) // 25)]
            query = np.vstack([goal.tcp_position[None, :], sampled, points[-1:], points[:1]])
            measured = signed_distances(body, position, orientation, query)
            threshold = float(np.clip(measured[0], 0.01, 0.06))
            closest, start = float(measured[1:-1].min()), float(measured[-1])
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
    def geometry(
        self,
        view: int,
        segments: list[Segment],
        goal: tasks.StageGoal,
        scene: SceneSpec | None = None,
        state: TwinState | None = None,
        task: tasks.TaskSpec | None = None,
        stage: int | None = None,
    ) -> ViewGeometry:
        """How ``view`` shows this step (``services.evaluator.perception``), computed once per step and view: the
        ranking round and the assessment ask the same view about the same candidates."""
        digest = hashlib.sha256(f"{view}|{goal.target}|{stage}|{task.name if task else ''}".encode())
        digest.update(np.ascontiguousarray(goal.tcp_position, dtype=np.float64).tobytes())
        if state is not None:
            digest.update(f"{state.scene_id}|{state.version}".encode())
        if scene is not None:  # the same state seen in an edited scene (tests add bodies) is another view
            digest.update("|".join(f"{b.name}{b.pose.position}" for b in scene.bodies).encode())
            digest.update(np.ascontiguousarray(state.joints, dtype=np.float64).tobytes())
        for segment in segments:
            digest.update(segment.id.to_bytes(4, "little"))
            digest.update(np.ascontiguousarray(segment.waypoints).tobytes())
        key = digest.digest()
        with self._truth_lock:
            cached = self._geometry.get(key)
        if cached is not None:
            return cached
        axes = (
            relation_axes(task, stage, scene, state)
            if task is not None and stage is not None and scene is not None and state is not None
            else None
        )
        camera = self._camera(view, scene, state)
        traces = {s.id: Trace.of(camera, s.waypoints, self._densified(s.waypoints)) for s in segments}
        paths = {s.id: np.asarray(s.waypoints) for s in segments}
        tcp = None if state is None else np.array(state.tcp.position)
        planned = plan_insets(camera, paths, tcp, self.inset, traces=traces) if tcp is not None else ()
        computed = view_geometry(
            camera,
            segments,
            goal.tcp_position,
            goal.target,
            scene,
            state,
            axes,
            held=state.attached if state is not None else None,
            occluders=self._occluders(scene, state) if scene is not None and state is not None else None,
            insets=planned,
            traces=traces,
        )
        with self._truth_lock:
            self._geometry[key] = computed
            while len(self._geometry) > 64:
                self._geometry.popitem(last=False)
        return computed

    def _densified(self, waypoints: np.ndarray) -> np.ndarray:
        """The path as every view's trace samples it (``shared.inset.PATH_SPACING``), computed once per path."""
        points = np.ascontiguousarray(waypoints, dtype=np.float64)
        key = points.tobytes()
        with self._truth_lock:
            dense = self._dense.get(key)
        if dense is None:
            dense = densify(points, PATH_SPACING)
            with self._truth_lock:
                self._dense[key] = dense
                while len(self._dense) > 256:
                    self._dense.popitem(last=False)
        return dense

    def _camera(self, view: int, scene: SceneSpec | None, state: TwinState | None) -> Camera:
        """The camera the render farm draws ``view`` with in this state (``shared.framing``: on the episode's
        workspace, from the scene as reset, or following the TCP); the view as written without a scene."""
        episode = (scene.task, scene.seed, tuple(b.pose.position for b in scene.bodies)) if scene else None
        tcp = None if state is None else np.array(state.tcp.position)
        return self._cameras.get(
            self.views[view],
            self.width,
            self.height,
            episode,
            lambda: framing.scene_workspace(scene) if scene is not None else None,
            tcp,
        )

    def _occluders(self, scene: SceneSpec, state: TwinState) -> Occluders:
        """The state's occluders, built once for all the views of a step."""
        digest = hashlib.sha256(f"{state.scene_id}|{state.version}".encode())
        digest.update("|".join(f"{b.name}{b.pose.position}" for b in scene.bodies).encode())
        digest.update(np.ascontiguousarray(state.joints, dtype=np.float64).tobytes())
        for body in state.bodies:
            digest.update(
                np.ascontiguousarray([*body.position, *body.orientation], dtype=np.float64).tobytes()
            )
        key = digest.digest()
        with self._truth_lock:
            cached = self._occluder_cache.get(key)
        if cached is None:
            cached = Occluders.of(scene, state)
            with self._truth_lock:
                self._occluder_cache[key] = cached
                while len(self._occluder_cache) > 8:
                    self._occluder_cache.popitem(last=False)
        return cached

    def view_clarity(
        self,
        view: int,
        segments: list[Segment],
        goal: tasks.StageGoal,
        scene: SceneSpec | None = None,
        state: TwinState | None = None,
    ) -> ViewClarity:
        """How well ``view`` shows this step, summarised into the parts of q."""
        return ViewClarity.of(self.geometry(view, segments, goal, scene, state))

    def clarity(
        self,
        view: int,
        segments: list[Segment],
        goal: tasks.StageGoal,
        scene: SceneSpec | None = None,
        state: TwinState | None = None,
    ) -> float:
        return self.view_clarity(view, segments, goal, scene, state).q

    # ---------------------------------------------------------------------------------------- answering
    def _noise(self, request: AssessRequest, view: int) -> NoiseSource:
        # Seeded by what the question is, not by the episode's random id: the same task, seed and stage see the
        # same fields in every run, so benchmarks and replays are reproducible. The prompt is not part of it:
        # variants of one seed that ask the same view of the same scene share their errors (common random
        # numbers), so what differs between them is what they do with the answers, not the luck of the draw.
        episode = f"{request.task.task}|{request.seed}|{request.task.stage.index}"
        return noise_source(self.config, episode, view, f"{request.step}|{request.kind}")

    def assess(
        self, request: AssessRequest, task: tasks.TaskSpec, scene: SceneSpec, state: TwinState
    ) -> AssessReply:
        stage = request.task.stage.index
        truth, goal = self.true_scores(task, scene, state, stage, request.segments)
        # The stage's orientation relationship, when the question asks for it: what the task file says is right
        # (privileged), as each view's drawn axes show it.
        relation = (
            tasks.true_relation(task, stage, scene, state)
            if request.task.stage.relation is not None
            else None
        )
        ids = [s.id for s in request.segments]
        true = np.array([truth[cid] for cid in ids])
        perceived_total = np.zeros((len(ids), 4))
        answers = []
        endpoints = np.array([s.waypoints[-1] for s in request.segments])
        tcp = np.array(state.tcp.position)
        for view in request.views:
            noise = self._noise(request, view)
            geometry = self.geometry(view, request.segments, goal, scene, state, task, stage)
            seen = perceive_scores(true, geometry, self.config, noise, endpoints)
            if request.prompt == "holistic":
                # One score for the whole candidate: the criteria as this view lets them be seen, weighed as the
                # paper weighs them. The holistic answer is no noisier than the structured one; what it loses is
                # the breakdown the loop uses afterwards.
                seen = np.repeat((seen @ DEFAULT_WEIGHTS)[:, None], 4, axis=1)
            # The protocol's integers, whatever was perceived: a VLM answers a 1-10 score as an integer.
            seen = answered_scores(seen)
            perceived_total += seen
            clarity = answered_clarity(perceive_clarity(ViewClarity.of(geometry).q, self.config, noise, tcp))
            seen_relation = (
                perceive_relation(relation, geometry.axes_visible, self.config, noise, tcp)
                if relation is not None and self.config.noise > 0
                else relation
            )
            picks = (
                [ids[i] for i in np.argsort(-(perceived_total @ DEFAULT_WEIGHTS), kind="stable")[:3]]
                if request.prompt == "pivot"
                else []
            )
            answers.append(
                ViewAssessment(
                    view=view,
                    valid=True,
                    clarity=clarity,
                    scores=_candidate_scores(ids, seen),
                    picks=picks,
                    relation=seen_relation,
                )
            )
        best = ids[int(np.argmax(perceived_total @ DEFAULT_WEIGHTS))]
        signals = self.signals(
            task,
            scene,
            state,
            stage,
            goal,
            next(s for s in request.segments if s.id == best),
        )
        # The assessment round records the truth for a study's analysis (services/cli/mechanisms.py).
        truth_record = _candidate_scores(ids, np.clip(true, 1.0, 10.0)) if request.kind == "assess" else []
        return AssessReply(
            evaluator=self.config.name,
            provider="oracle",
            kind=request.kind,
            views=answers,
            signals=signals,
            latency_ms=0.0,
            template_version=TEMPLATE_VERSION,
            truth=truth_record,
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
        """Gripper, stage transition and completion, judged for the best candidate's endpoint; whether an earlier
        stage's result no longer holds, judged of the state (``services.evaluator.completion``).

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
            # Of the state the step starts from, not of the candidate: exact, as the completion check's answer.
            regress_to=lost_precondition(task, stage, scene, state),
        )
