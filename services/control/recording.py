"""An episode as a Rerun recording (https://rerun.io): what robotics people open an episode in.

One recording per episode, on a ``step`` timeline (one tick per planning step):

    world/bodies/<name>        the scene's bodies (boxes, cylinders, spheres, compound parts, meshes) at their poses
    world/tcp                  the TCP's pose at the step's start; world/tcp_path: the path so far
    world/candidates/feasible  every kept candidate as its line strip (whole or its prefix), coloured as in the
                               overlays (shared/palette.py), labelled "T3 ok" / "T5 prefix:collision:bowl@6"
    world/candidates/dropped   every dropped candidate, start to sampled target, faded, labelled with its reason
    world/chosen               the chosen segment, thicker
    views/view_<v>, views/layout  the active views' images and the layout (cleared when a view is not active)
    scores/chosen, scores/candidates/T<id>, views/alpha/view_<v>, step/feasible, step/vlm_calls, step/total_ms
    step/outcome               what the step led to, as a text log

``ag export EPISODE --rerun FILE.rrd`` writes a stored episode; ``[control] rerun`` logs live while episodes run
("spawn": the Rerun viewer, "FILE.rrd": a file per episode). Rerun is the ``bench`` extra (``rerun-sdk``); this
module imports it, so only the tools and a control service configured to log import this module.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rerun as rr

from services.control.records import EpisodeRecord, StepRecord
from shared.messages import BodySpec, SceneSpec, TwinState
from shared.palette import colour_rgb, label

log = logging.getLogger(__name__)

APPLICATION = "antigrounding"
TIMELINE = "step"
DROPPED_ALPHA = 70  # dropped candidates are drawn faded: where the sampler looked, not where the robot may go
STRIP_RADIUS = 0.002
CHOSEN_RADIUS = 0.005


def recording_path(template: str, episode_id: str) -> Path:
    """Where ``[control] rerun = "FILE.rrd"`` writes an episode: ``{episode}`` in the name is the episode id; a
    name without it gets ``-<episode id>`` before its suffix, so one episode never overwrites another."""
    if "{episode}" in template:
        return Path(template.replace("{episode}", episode_id))
    path = Path(template)
    return path.with_name(f"{path.stem}-{episode_id}{path.suffix}")


def _rgba(body: BodySpec, color: tuple[float, float, float, float] | None = None) -> list[int]:
    return [round(255 * c) for c in (color or body.color)]


class EpisodeRecording:
    """Writes one episode's steps to a Rerun recording stream (a file, or a spawned viewer)."""

    def __init__(self, record: EpisodeRecord, image_path: Callable[[str], Path | None]) -> None:
        self.record = record
        self._image_path = image_path
        self.stream = rr.RecordingStream(APPLICATION, recording_id=record.id)
        self._scene_logged = False
        self._tcp_path: list[tuple[float, float, float]] = []
        self._views_shown: set[str] = set()

    # ------------------------------------------------------------------------------------------ sinks
    def save(self, path: Path) -> EpisodeRecording:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.stream.save(path)
        return self

    def spawn(self) -> EpisodeRecording:
        self.stream.spawn()
        return self

    def close(self) -> None:
        self.stream.flush()
        self.stream.disconnect()

    # ------------------------------------------------------------------------------------------ logging
    def log_step(self, step: StepRecord) -> None:
        stream = self.stream
        stream.set_time(TIMELINE, sequence=step.index)
        if not self._scene_logged and self.record.scene is not None:
            self._log_scene(SceneSpec.model_validate(self.record.scene))
        state = TwinState.model_validate(step.state) if step.state is not None else None
        if state is not None:
            self._log_state(state)
        self._log_candidates(step)
        self._log_images(step)
        self._log_scores(step)
        stream.log("step/outcome", rr.TextLog(f"step {step.index} [{step.stage_name}]: {step.outcome}"))

    def log_episode(self) -> None:
        for step in self.record.steps:
            self.log_step(step)

    def _log_scene(self, scene: SceneSpec) -> None:
        """Each body's geometry once, static, in its own frame; the poses come per step as transforms."""
        self.stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for body in scene.bodies:
            entity = f"world/bodies/{rr.escape_entity_path_part(body.name)}"
            position, orientation = body.pose.position, body.pose.orientation
            self.stream.log(entity, rr.Transform3D(translation=position, quaternion=orientation))
            parts = [(body.shape, body.size, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), body.color)]
            if body.shape == "compound":
                parts = [
                    (p.shape, p.size, p.pose.position, p.pose.orientation, p.color or body.color)
                    for p in body.parts
                    if p.role != "collision"
                ]
            for index, (shape, size, offset, rotation, color) in enumerate(parts):
                self._log_shape(f"{entity}/shape_{index}", body, shape, size, offset, rotation, color)
        self._scene_logged = True

    def _log_shape(
        self,
        entity: str,
        body: BodySpec,
        shape: str,
        size: list[float],
        offset: tuple[float, float, float],
        rotation: tuple[float, float, float, float],
        color: tuple[float, float, float, float],
    ) -> None:
        rgba = [_rgba(body, color)]
        pose = {
            "centers": [offset],
            "quaternions": [rotation],
            "colors": rgba,
            "labels": [body.label or body.name],
        }
        if shape == "box":
            archetype = rr.Boxes3D(half_sizes=[[s / 2 for s in size[:3]]], fill_mode="solid", **pose)
        elif shape == "cylinder":
            archetype = rr.Cylinders3D(radii=[size[0]], lengths=[size[1]], fill_mode="solid", **pose)
        elif shape == "sphere":
            archetype = rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], fill_mode="solid", **pose)
        elif shape == "mesh" and body.mesh is not None:
            archetype = rr.Mesh3D(
                vertex_positions=np.asarray(body.mesh.vertices, dtype=np.float32),
                triangle_indices=np.asarray(body.mesh.faces, dtype=np.uint32),
                albedo_factor=rgba[0],
            )
        else:  # a mesh body without triangles: its bounding box
            archetype = rr.Boxes3D(half_sizes=[[s / 2 for s in size[:3]]], **pose)
        self.stream.log(entity, archetype, static=True)

    def _log_state(self, state: TwinState) -> None:
        for body in state.bodies:
            entity = f"world/bodies/{rr.escape_entity_path_part(body.name)}"
            self.stream.log(entity, rr.Transform3D(translation=body.position, quaternion=body.orientation))
        self.stream.log(
            "world/tcp",
            rr.Transform3D(translation=state.tcp.position, quaternion=state.tcp.orientation),
            rr.TransformAxes3D(0.05),
        )
        self._tcp_path.append(tuple(state.tcp.position))
        if len(self._tcp_path) > 1:
            self.stream.log("world/tcp_path", rr.LineStrips3D([self._tcp_path], colors=[[40, 40, 40]]))

    def _log_candidates(self, step: StepRecord) -> None:
        paths = {int(s["id"]): np.asarray(s["waypoints"], dtype=float) for s in step.segments}
        start = TwinState.model_validate(step.state).tcp.position if step.state is not None else None
        kept: list[tuple[np.ndarray, list[int], str]] = []
        dropped: list[tuple[np.ndarray, list[int], str]] = []
        for candidate in step.candidates:
            text = f"{label(candidate.id)} {candidate.reason or candidate.status}"
            if candidate.id in paths:
                kept.append((paths[candidate.id], [*colour_rgb(candidate.id), 255], text))
            elif start is not None:
                strip = np.asarray([start, candidate.target], dtype=float)
                dropped.append((strip, [*colour_rgb(candidate.id), DROPPED_ALPHA], text))
        for entity, strips in (("world/candidates/feasible", kept), ("world/candidates/dropped", dropped)):
            if strips:
                self.stream.log(
                    entity,
                    rr.LineStrips3D(
                        [s for s, _, _ in strips],
                        colors=[c for _, c, _ in strips],
                        labels=[t for _, _, t in strips],
                        radii=STRIP_RADIUS,
                    ),
                )
            else:
                self.stream.log(entity, rr.Clear(recursive=False))
        if step.chosen is not None and step.chosen in paths:
            self.stream.log(
                "world/chosen",
                rr.LineStrips3D(
                    [paths[step.chosen]],
                    colors=[[*colour_rgb(step.chosen), 255]],
                    labels=[f"{label(step.chosen)} chosen"],
                    radii=CHOSEN_RADIUS,
                ),
            )
        else:
            self.stream.log("world/chosen", rr.Clear(recursive=False))

    def _log_images(self, step: StepRecord) -> None:
        shown: set[str] = set()
        for view, name in step.images.items():
            path = self._image_path(name)
            if path is None:
                continue
            entity = "views/layout" if view == "layout" else f"views/view_{view}"
            self.stream.log(entity, rr.EncodedImage(path=path))
            shown.add(entity)
        for entity in self._views_shown - shown:  # a view no longer active shows nothing, not an old image
            self.stream.log(entity, rr.Clear(recursive=False))
        self._views_shown = shown

    def _log_scores(self, step: StepRecord) -> None:
        if step.chosen_score is not None:
            self.stream.log("scores/chosen", rr.Scalars(step.chosen_score))
        for candidate in step.candidates:
            if candidate.score is not None:
                self.stream.log(f"scores/candidates/{label(candidate.id)}", rr.Scalars(candidate.score))
        for view in step.views:
            if view.get("alpha") is not None:
                self.stream.log(f"views/alpha/view_{view['view']}", rr.Scalars(float(view["alpha"])))
        self.stream.log("step/feasible", rr.Scalars(step.feasible))
        self.stream.log("step/vlm_calls", rr.Scalars(step.vlm_calls))
        self.stream.log("step/total_ms", rr.Scalars(step.timings_ms.get("total_ms", 0.0)))


def write_recording(record: EpisodeRecord, image_path: Callable[[str], Path | None], path: Path) -> Path:
    """A stored episode, every step, as one ``.rrd`` file."""
    recording = EpisodeRecording(record, image_path).save(path)
    try:
        recording.log_episode()
    finally:
        recording.close()
    return path
