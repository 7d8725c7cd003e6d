"""``ag bench legibility``: can a model read the visual prompt? Label collisions, legible candidates, framing.

    ag bench legibility [--tasks all] [--seed 0] [--scenes 5] [--store PATH [--episodes 20]] [--min-path-px 48]
                        [--fine-views FILE [--fine-stages grasp,place,place_into]] [--out DIR] [--json]

Scenes come from every task's scripted reference solution (``services.cli.reference``), or with ``--store`` from
the recorded steps of a study (an episode store written by ``ag bench tasks`` or control). Reference scenes: the
twin is reset (``--seed``) and the reference solution runs through the twin's own filter and gate; before
``--scenes`` of its moves, evenly spread over the run, the state is kept together with a candidate set drawn as
the control loop draws it (``ProposalSampler`` at that move's stage step t', guided toward where the reference goes
next, filtered by the twin: every candidate feasible, cut to its prefix or dropped as the filter decides).

Every scene is rendered in every view exactly as the render farm draws it ([render] settings of the config,
``--set render.views_file=...`` for other views), and fusion's ``Decider`` picks the three active views (Eq. 1, the
replacement loop) with the config's oracle evaluators, as it does in an episode (reference scenes carry the active
views from one move to the next within a task; recorded steps use the active views they recorded). Measured per
view (``services.render.legibility``) and summed over views and scenes:

- ``label_overlap_rate``: colliding label pairs / label pairs (boxes that intersect, or a label over another's
  marker; candidate ids and Set-of-Mark numbers);
- ``legible_rate``: legible candidates / candidates (path ≥ ``--min-path-px`` in the frame, 48 by default: a
  direction is read against the objects around it, which takes a line of a few label heights, and a label is about
  20 px tall; direction told apart from every other candidate's, 10° or endpoints 12 px apart; endpoint in the frame
  and not hidden by a body or the arm; label clear and inside the frame);
- ``median_path_px``, ``indistinct_rate`` and ``target_visible_rate`` (the views that show the stage's target:
  its ``target`` body, or the ``object`` a grasp stage approaches) say which of these a reading fails;
- ``workspace_fill``: the mean share of the image covered by the task's workspace (the box around the task's bodies
  over the run and every TCP waypoint of the reference solution, or of the recorded steps);
- with the detail insets of ``[render.inset]`` (on by default; ``--set render.inset.enabled=false`` measures
  without them), a candidate is legible in a view when it is legible in the view or in one of its insets:
  ``inset_view_rate`` (views that carry one), ``insets_per_inset_view`` (how many those carry, at most
  ``[render.inset] count``), ``inset_zoom_median`` (over every inset drawn) and ``by_inset_rate`` (candidates
  legible only through an inset);
- the same over the three active views (``active_*``: the layout the model is sent), and per view id and per task.

``--fine-views FILE`` evaluates per-stage framing (issue 32 §2): the steps of the ``--fine-stages`` kinds (the fine
ones, grasp and place, by default) are drawn with the views of FILE (a views file whose views come closer to the
gripper), every other step with ``[render] views_file``; the JSON names both.

The exit status is 1 when a target is missed (``label_overlap_rate`` = 0, ``active_legible_rate`` ≥ 0.9,
``active_view_legible_rate`` ≥ 0.6, ``workspace_fill`` ≥ 0.5). The JSON states the threshold it judged with
(``min_path_px``) and the median path length in the active views (``active_median_path_px``). A benchmark, not a test: it takes about a minute on two shared cores.
"""

from __future__ import annotations

import asyncio
import os
import statistics
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, get_args

import numpy as np

from services.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    add_config_args,
    load_config,
    print_result,
    provenance,
    run,
    task_list,
    tool_parser,
)
from services.cli.reference import ReferenceSolver, ScriptFailure
from services.control.planner import DirectionalPrior, ProposalSampler, schedule
from services.control.store import EpisodeStore
from services.evaluator.oracle import Oracle
from services.fusion.decider import Decider
from services.render.legibility import MIN_PATH_PX, ViewReading, read_view
from services.render.renderer import SceneMirror
from services.twin.twin import DigitalTwin
from shared import framing, tasks
from shared.cameras import ViewSpec, load_views
from shared.config import resolve_path
from shared.errors import AGError, ConfigError
from shared.imaging import encode_png
from shared.messages import (
    LAYOUT_VIEW,
    AssessReply,
    AssessRequest,
    DecideReply,
    DecideRequest,
    FilterRequest,
    Gripper,
    SceneSpec,
    Segment,
    TwinState,
    ValidateReply,
    ViewImage,
)
from shared.settings.control import PlannerConfig
from shared.settings.evaluator import OracleEvaluatorConfig
from shared.settings.project import ProjectConfig
from shared.sim import cell
from shared.sim.bullet import pb

TARGETS = {
    "label_overlap_rate": 0.0,
    "active_legible_rate": 0.9,
    "active_view_legible_rate": 0.6,
    "workspace_fill": 0.5,
}
_SECRET = b"bench-legibility-" + b"0" * 16  # tokens issued here are never verified by anyone


@dataclass
class Scene:
    """One step to render: a state of a task with its feasible candidates."""

    task: str
    label: str
    stage: int
    state: TwinState
    segments: list[Segment]
    axes: list[str]
    active_views: list[int] = field(default_factory=list)  # recorded steps: what fusion chose then


@dataclass
class TaskScenes:
    task: tasks.TaskSpec
    scene: SceneSpec
    steps: list[Scene]
    tcp_points: list[np.ndarray]  # every TCP waypoint of the run: part of the workspace the task uses


# ------------------------------------------------------------------------------------------ reference scenes
class _Recorder(ReferenceSolver):
    """The reference solution, keeping the state and a control-loop candidate set before each of its moves."""

    def __init__(
        self, twin: DigitalTwin, sampler: ProposalSampler, planner: PlannerConfig, seed: int
    ) -> None:
        super().__init__(twin)
        self.sampler, self.planner = sampler, planner
        self.rng = np.random.default_rng(seed)
        self.kept: list[Scene] = []
        self.tcp_points: list[np.ndarray] = [self.tcp()]
        self._stage_steps: dict[int, int] = defaultdict(int)

    def move(self, stage: int, target: np.ndarray, gripper: Gripper = "none") -> ValidateReply:
        state = self.twin.snapshot()
        here = np.array(state.tcp.position)
        t_stage = self._stage_steps[stage]
        self._stage_steps[stage] += 1
        # A guided prior: the direction the reference takes is where a well-scored step would point the sampler.
        prior = DirectionalPrior.from_scores(here, [np.asarray(target)], [1.0])
        proposals = self.sampler.propose(here, schedule(self.planner, t_stage), prior, self.rng)
        filtered = self.twin.filter(
            FilterRequest(
                episode_id=self.twin.episode_id, version=self.twin.version, stage=stage, proposals=proposals
            )
        )
        segments = [o.segment for o in filtered.outcomes if o.segment is not None]
        spec = self.task.stages[stage]
        axes = [spec.object] + ([spec.target] if spec.target else []) if spec.orientation != "none" else []
        if segments:
            label = f"{self.task.name} move {self.moves} ({spec.name}, t'={t_stage})"
            self.kept.append(Scene(self.task.name, label, stage, state, segments, axes))
        reply = super().move(stage, target, gripper)
        # Moves are straight: the TCP after each one bounds the whole path the run takes.
        self.tcp_points.append(self.tcp())
        return reply


def reference_scenes(config: ProjectConfig, names: list[str], seed: int, per_task: int) -> list[TaskScenes]:
    twin = DigitalTwin(config.twin, "bench", _SECRET)
    sampler = ProposalSampler(config.planner)
    out = []
    try:
        for name in names:
            task = tasks.load_task(name)
            twin.reset(f"legibility-{name}", name, seed)
            recorder = _Recorder(twin, sampler, config.planner, seed)
            try:
                recorder.run()
            except ScriptFailure as failure:
                raise AGError(
                    f"{name}: the reference solution failed with seed {seed}: {failure}"
                ) from failure
            kept = recorder.kept
            picks = sorted({round(float(k)) for k in np.linspace(0, len(kept) - 1, min(per_task, len(kept)))})
            scene = twin.scene
            if scene is None:
                raise AGError(f"{name}: the twin holds no scene after its reset")
            out.append(TaskScenes(task, scene, [kept[k] for k in picks], recorder.tcp_points))
    finally:
        twin.close()
    return out


def store_scenes(config: ProjectConfig, path: str, episodes: int) -> list[TaskScenes]:
    """The recorded steps of a study: every step with its state, feasible segments and active views."""
    store = EpisodeStore.existing(resolve_path(path))
    out = []
    try:
        for record in store.list(limit=episodes):
            record = store.require(record.id)
            if record.scene is None or not record.steps:
                continue
            task = tasks.load_task(record.task)
            scene = SceneSpec.model_validate(record.scene)
            steps, points = [], []
            for step in record.steps:
                if step.state is None or not step.segments:
                    continue
                state = TwinState.model_validate(step.state)
                segments = [Segment.model_validate(s) for s in step.segments]
                points.append(np.array(state.tcp.position))
                points.extend(np.asarray(s.waypoints[-1]) for s in segments if s.id == step.chosen)
                spec = task.stages[step.stage]
                axes = (
                    [spec.object] + ([spec.target] if spec.target else [])
                    if spec.orientation != "none"
                    else []
                )
                label = f"{record.id} step {step.index}"
                steps.append(
                    Scene(record.task, label, step.stage, state, segments, axes, list(step.active_views))
                )
            if steps:
                out.append(TaskScenes(task, scene, steps, points))
    finally:
        store.close()
    return out


# ------------------------------------------------------------------------------------------------ measuring
def _bodies_box(mirror: SceneMirror) -> list[tuple[np.ndarray, np.ndarray]]:
    world = mirror.world
    if world is None:
        return []
    boxes = []
    for name, body in world.ids.items():
        if name not in framing.FIXTURES:
            lo, hi = pb.getAABB(body, world.links[name], physicsClientId=world.client)
            boxes.append((np.array(lo), np.array(hi)))
    return boxes


class FineFraming(NamedTuple):
    """Per-stage framing (``--fine-views``): the views the steps of these stage kinds are drawn with."""

    views: dict[int, ViewSpec]
    kinds: frozenset[str]


class _Fusion:
    """Fusion's own decision step with the config's oracle evaluators, over images rendered here."""

    def __init__(
        self, config: ProjectConfig, views: dict[int, ViewSpec], fine: dict[int, ViewSpec] | None = None
    ) -> None:
        specs = [e for e in config.evaluators if isinstance(e, OracleEvaluatorConfig)]
        if not specs:
            raise ConfigError(
                "ag bench legibility asks the oracle evaluator: the config has no oracle evaluator"
            )
        self.names = [s.name for s in specs]
        width, height = config.render.width, config.render.height
        inset = config.render.inset.requested()
        # The oracle perceives each view through the camera the image was drawn with: the fine stages' views there.
        self.oracle_sets = {
            drawn_fine: {s.name: Oracle(s, drawn, width, height, inset) for s in specs}
            for drawn_fine, drawn in ((False, views), (True, fine or views))
        }
        self.fine = False  # this step is drawn with the fine stages' views
        self.images: dict[int, ViewImage] = {}
        self.context: tuple[tasks.TaskSpec, SceneSpec, TwinState] | None = None
        self.decider = Decider(config.fusion, sorted(views), self._render, self._ask)

    async def _render(self, request: DecideRequest, views: list[int]) -> dict[int, ViewImage]:
        return {v: self.images[v] for v in views}

    async def _ask(self, name: str, request: AssessRequest) -> AssessReply:
        if self.context is None:
            raise AGError("no scene to assess")
        return self.oracle_sets[self.fine][name].assess(request, *self.context)

    def choose(
        self, task: tasks.TaskSpec, scene: SceneSpec, step: Scene, active: list[int], index: int
    ) -> DecideReply:
        request = DecideRequest(
            episode_id=f"legibility-{task.name}",
            step=index,
            version=step.state.version,
            task=task.context(step.stage),
            segments=step.segments,
            evaluators=self.names,
            active_views=active,
            axes=step.axes,
        )
        self.context = (task, scene, step.state)
        return asyncio.run(self.decider.decide(request))


def _summary(readings: list[ViewReading], min_path_px: float) -> dict[str, Any]:
    pairs = sum(r.label_pairs for r in readings)
    candidates = sum(len(r.candidates) for r in readings)
    hidden = [c.hidden_by for r in readings for c in r.candidates if c.hidden_by is not None]
    paths = [c.path_px for r in readings for c in r.candidates]
    targeted = [r.target_visible for r in readings if r.target_visible is not None]
    zooms = [zoom for r in readings for zoom in r.inset_zooms]
    with_insets = [len(r.inset_zooms) for r in readings if r.inset_zooms]
    return {
        "label_overlap_rate": round(sum(r.colliding_pairs for r in readings) / pairs, 4) if pairs else 0.0,
        "legible_rate": round(sum(r.legible for r in readings) / candidates, 4) if candidates else 0.0,
        "workspace_fill": round(statistics.fmean(r.workspace_fill for r in readings), 4) if readings else 0.0,
        "workspace_shown": round(statistics.fmean(r.workspace_shown for r in readings), 4)
        if readings
        else 0.0,
        "labels_outside_frame": sum(r.labels_outside for r in readings),
        "short_path_rate": round(sum(p < min_path_px for p in paths) / candidates, 4) if candidates else 0.0,
        "median_path_px": round(statistics.median(paths), 1) if paths else 0.0,
        "indistinct_rate": round(sum(not c.distinct for r in readings for c in r.candidates) / candidates, 4)
        if candidates
        else 0.0,
        "target_visible_rate": round(sum(targeted) / len(targeted), 4) if targeted else None,
        "hidden_rate": round(len(hidden) / candidates, 4) if candidates else 0.0,
        "hidden_by_robot_rate": round(sum(h == "robot" for h in hidden) / candidates, 4)
        if candidates
        else 0.0,
        "views_measured": len(readings),
        "inset_view_rate": round(len(with_insets) / len(readings), 4) if readings else 0.0,
        "insets_per_inset_view": round(statistics.fmean(with_insets), 3) if with_insets else None,
        "inset_zoom_median": statistics.median(zooms) if zooms else None,
        "by_inset_rate": round(sum(c.by_inset for r in readings for c in r.candidates) / candidates, 4)
        if candidates
        else 0.0,
    }


def measure(
    config: ProjectConfig,
    sources: list[TaskScenes],
    out: Path | None,
    min_path_px: float = MIN_PATH_PX,
    fine: FineFraming | None = None,
) -> dict[str, Any]:
    """``fine``: the views the steps of its stage kinds are drawn with instead (``--fine-views``)."""
    width, height, marks = config.render.width, config.render.height, config.render.marks
    views = load_views(resolve_path(config.render.views_file))
    fusion = _Fusion(config, views, fine.views if fine is not None else None)
    every: list[ViewReading] = []
    active_readings: list[ViewReading] = []
    per_view: dict[int, list[ViewReading]] = defaultdict(list)
    per_task: dict[str, list[ViewReading]] = defaultdict(list)
    chosen: dict[int, int] = defaultdict(int)
    layouts: list[tuple[int, int]] = []  # (candidates legible in some active view, candidates) per step
    mirror = SceneMirror(config.render.renderer)
    try:
        for source in sources:
            mirror.load(source.scene)
            boxes = _bodies_box(mirror)
            for step in source.steps:  # the bodies wherever the run takes them
                mirror.apply(step.state)
                boxes += _bodies_box(mirror)
            workspace = framing.workspace_box(boxes, source.tcp_points[0], cell.TABLE_HEIGHT)
            workspace = (
                np.minimum(workspace[0], np.min(source.tcp_points, axis=0) - framing.WORKSPACE_MARGIN),
                np.maximum(workspace[1], np.max(source.tcp_points, axis=0) + framing.WORKSPACE_MARGIN),
            )
            active: list[int] = []
            for index, step in enumerate(source.steps):
                mirror.apply(step.state)
                stage = source.task.stages[step.stage]
                readings: dict[int, ViewReading] = {}
                fusion.images = {}
                fusion.fine = fine is not None and stage.kind in fine.kinds
                drawn_with = fine.views if fusion.fine else views
                for view_id, spec in drawn_with.items():
                    view, reading = read_view(
                        mirror,
                        spec,
                        width,
                        height,
                        step.segments,
                        marks,
                        workspace,
                        step.axes,
                        min_path_px=min_path_px,
                        target=stage.target or stage.object,
                        inset=config.render.inset.requested(),
                    )
                    readings[view_id] = reading
                    fusion.images[view_id] = ViewImage(
                        view=view_id, png=encode_png(view.image), width=width, height=height
                    )
                if step.active_views:
                    active = step.active_views
                    layout = None
                else:
                    reply = fusion.choose(source.task, source.scene, step, active, index)
                    active = reply.active_views
                    layout = next((i.png for i in reply.images if i.view == LAYOUT_VIEW), None)
                for view_id, reading in readings.items():
                    every.append(reading)
                    per_view[view_id].append(reading)
                    per_task[source.task.name].append(reading)
                shown = [readings[v] for v in active if v in readings]
                for reading in shown:
                    active_readings.append(reading)
                    chosen[reading.view] += 1
                readable = {c.id for r in shown for c in r.candidates if c.legible}
                layouts.append((len(readable), len(step.segments)))
                if out is not None and layout is not None:
                    out.mkdir(parents=True, exist_ok=True)
                    name = "".join(ch if ch.isalnum() or ch in "-_=" else "_" for ch in step.label)
                    (out / f"{name}.png").write_bytes(layout)
    finally:
        mirror.close()
    overall = _summary(every, min_path_px)
    act = _summary(active_readings, min_path_px)
    result: dict[str, Any] = {
        "min_path_px": min_path_px,
        "active_median_path_px": act["median_path_px"],
        "label_overlap_rate": overall["label_overlap_rate"],
        "legible_rate": overall["legible_rate"],
        "workspace_fill": overall["workspace_fill"],
        "active_legible_rate": round(sum(a for a, _ in layouts) / max(1, sum(n for _, n in layouts)), 4),
        "active_view_legible_rate": act["legible_rate"],
        "active_label_overlap_rate": act["label_overlap_rate"],
        "active_workspace_fill": act["workspace_fill"],
        "overall": overall,
        "active": act,
        "per_view": {
            str(v): {
                **_summary(r, min_path_px),
                "times_active": chosen.get(v, 0),
                "name": views[v].name,
                "framing": views[v].framing,
            }
            for v, r in sorted(per_view.items())
        },
        "per_task": {name: _summary(r, min_path_px) for name, r in sorted(per_task.items())},
        "scenes": sum(len(s.steps) for s in sources),
        "candidates": sum(len(step.segments) for s in sources for step in s.steps),
        "views_file": config.render.views_file,
        "fine_stages": None if fine is None else sorted(fine.kinds),
        "inset": config.render.inset.model_dump() if config.render.inset.enabled else None,
        "resolution": f"{width}x{height}",
    }
    return result


def main(argv: list[str], prog: str = "ag bench legibility") -> int:
    parser = tool_parser(prog, __doc__)
    add_config_args(parser)
    parser.add_argument("--tasks", default="all", help="comma-separated task names, or all")
    parser.add_argument("--seed", type=int, default=0, help="the reset seed of every task (reference scenes)")
    parser.add_argument(
        "--scenes", type=int, default=5, help="scenes per task, spread over its reference run"
    )
    parser.add_argument("--store", help="measure the recorded steps of this episode store instead")
    parser.add_argument(
        "--episodes", type=int, default=20, help="with --store: the newest this many episodes"
    )
    parser.add_argument(
        "--min-path-px",
        type=float,
        default=MIN_PATH_PX,
        help=f"path length in pixels from which a candidate can be read (default {MIN_PATH_PX:g})",
    )
    parser.add_argument(
        "--fine-views",
        help="draw the steps of the --fine-stages kinds with this views file (per-stage framing)",
    )
    parser.add_argument(
        "--fine-stages",
        default="grasp,place,place_into",
        help="with --fine-views: the stage kinds drawn with it (default grasp,place,place_into)",
    )
    parser.add_argument("--out", help="write every step's layout image (PNG) here")
    parser.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    args = parser.parse_args(argv)
    if args.scenes < 1 or args.episodes < 1 or args.min_path_px < 0:
        parser.error("--scenes >= 1, --episodes >= 1, --min-path-px >= 0")

    def body() -> int:
        config, _ = load_config(args)
        names = task_list(args.tasks)  # an unknown task is bad input (exit 2) before anything runs
        fine = None
        if args.fine_views:
            kinds = frozenset(k.strip() for k in args.fine_stages.split(",") if k.strip())
            unknown = sorted(kinds - set(get_args(tasks.StageKind)))
            if unknown:
                raise ConfigError(
                    f"--fine-stages: unknown stage kinds {unknown} (known: {list(get_args(tasks.StageKind))})"
                )
            fine = FineFraming(load_views(resolve_path(args.fine_views)), kinds)
            if set(fine.views) != set(load_views(resolve_path(config.render.views_file))):
                raise ConfigError(
                    f"--fine-views {args.fine_views}: its view ids differ from [render] views_file's"
                )
        started = time.perf_counter()
        sources = (
            store_scenes(config, args.store, args.episodes)
            if args.store
            else reference_scenes(config, names, args.seed, args.scenes)
        )
        if not sources:
            raise AGError("no scenes to measure (an empty store?)")
        result = measure(config, sources, Path(args.out) if args.out else None, args.min_path_px, fine)
        if fine is not None:
            result["fine_views"] = args.fine_views
        result["targets"] = TARGETS
        met = (
            result["label_overlap_rate"] <= TARGETS["label_overlap_rate"]
            and result["active_legible_rate"] >= TARGETS["active_legible_rate"]
            and result["active_view_legible_rate"] >= TARGETS["active_view_legible_rate"]
            and result["workspace_fill"] >= TARGETS["workspace_fill"]
        )
        result["met"] = met
        result["elapsed_s"] = round(time.perf_counter() - started, 1)
        result["machine"] = f"{os.cpu_count()} cores"
        result.update(provenance("ag bench legibility", argv))
        print_result(result, args.json)
        return EXIT_OK if met else EXIT_FAILED

    return run(prog, body)
