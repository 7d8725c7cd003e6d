"""A render worker's simulator mirror: the scene once, published twin states applied by version, views drawn.

The mirror holds the scene once and applies published twin states (poses, joints, jaw) by version; it never
reloads the scene per request. At load it takes the episode's workspace (the task's bodies and the start TCP as
reset, ``shared.framing``) which views framed on the workspace are aimed at. The candidates, marks and labels are
drawn by ``overlay.py``.
"""

from __future__ import annotations

import importlib.util
import logging
from dataclasses import dataclass

import cv2
import numpy as np

from services.render import overlay
from services.render.labels import Box
from services.render.layers import StaticLayer, composite
from shared import framing
from shared.cameras import Camera, ViewSpec, WristCamera
from shared.errors import StateError
from shared.geometry import quat_to_matrix
from shared.imaging import encode_png, set_of_marks
from shared.inset import Inset, InsetSpec, plan_insets
from shared.messages import SceneSpec, Segment, TwinState
from shared.sim import ur5e
from shared.sim.bullet import pb
from shared.sim.world import World

log = logging.getLogger("ag.render")
OCCLUSION_MARGIN = overlay.OCCLUSION_MARGIN


@dataclass
class View:
    """A drawn view: the RGB image, metric camera depth, the body-id mask when asked for, and the overlay report."""

    image: np.ndarray
    depth: np.ndarray
    segmentation: np.ndarray | None  # PyBullet's object id + ((link index + 1) << 24), -1 for background
    drawn: overlay.Drawn
    # The detail insets pasted into this view (shared/inset.py), each with its own render as drawn before pasting.
    insets: tuple[tuple[Inset, View], ...] = ()


def _egl_plugin_path() -> str | None:
    spec = importlib.util.find_spec("eglRenderer")
    return spec.origin if spec and spec.origin else None


class SceneMirror:
    """One render-only ``World`` kept in step with the twin's published states."""

    def __init__(self, renderer: str = "auto") -> None:
        self.requested_renderer = renderer
        self.renderer_name = "none"
        self.world: World | None = None
        self.state: TwinState | None = None
        self.workspace: tuple[np.ndarray, np.ndarray] | None = None
        self.static: StaticLayer | None = None
        self._cameras = framing.FramedCameras()
        self._pb_renderer = pb.ER_TINY_RENDERER

    @property
    def scene_id(self) -> str | None:
        return None if self.world is None else self.world.scene_id

    @property
    def version(self) -> int | None:
        return None if self.state is None else self.state.version

    def _world(self) -> World:
        if self.world is None:
            raise StateError("the render mirror holds no scene yet")
        return self.world

    def load(self, scene: SceneSpec) -> None:
        self.close()
        self._pb_renderer, self.renderer_name = pb.ER_TINY_RENDERER, "tiny"
        self.world = World(scene, gravity=False, on_connect=self._choose_renderer)
        self.state = None
        self.workspace = framing.scene_workspace(scene)  # as the oracle evaluator frames it
        self._cameras.clear()
        # TinyRenderer only: EGL draws the whole scene in one pass (its cost does not grow with covered pixels).
        if self._pb_renderer == pb.ER_TINY_RENDERER:
            self.static = StaticLayer(scene, self.world)

    def _choose_renderer(self, client: int) -> None:
        if self.requested_renderer not in ("auto", "egl"):
            return
        path = _egl_plugin_path()
        plugin = pb.loadPlugin(path, "_eglRendererPlugin", physicsClientId=client) if path else -1
        if plugin >= 0:
            self._pb_renderer, self.renderer_name = pb.ER_BULLET_HARDWARE_OPENGL, "egl"
        elif self.requested_renderer == "egl":
            log.warning("EGL renderer requested but the plugin did not load: falling back to TinyRenderer")

    def apply(self, state: TwinState) -> None:
        self._world().apply(state)
        self.state = state

    def close(self) -> None:
        if self.static is not None:
            self.static.close()
            self.static = None
        if self.world is not None:
            self.world.close()
            self.world = None

    # ------------------------------------------------------------------------------------------ drawing
    def wrist(self, camera: WristCamera) -> ViewSpec:
        """The wrist camera where the mirrored arm's flange is now (view ``WRIST_VIEW`` of a request)."""
        return camera.spec(self._world().tcp_matrix() @ ur5e.TCP_TO_FLANGE)

    def camera(self, spec: ViewSpec, width: int, height: int) -> Camera:
        """The camera ``spec`` renders through now: its framing applied to this episode's workspace and TCP."""
        tcp = None if self.state is None else np.array(self.state.tcp.position)
        return self._cameras.get(spec, width, height, self.scene_id, lambda: self.workspace, tcp)

    def render(
        self,
        spec: ViewSpec,
        width: int,
        height: int,
        segments: list[Segment],
        marks: bool,
        axes: list[str],
        tcp_ring: bool = True,
        inset: InsetSpec | None = None,
    ) -> bytes:
        view = self.draw(spec, width, height, segments, marks, axes, tcp_ring=tcp_ring, inset=inset)
        return encode_png(view.image)

    def draw(
        self,
        spec: ViewSpec,
        width: int,
        height: int,
        segments: list[Segment],
        marks: bool,
        axes: list[str],
        segmentation: bool = False,
        tcp_ring: bool = True,
        inset: InsetSpec | None = None,
    ) -> View:
        """One view with its overlays, and what was drawn where (``segmentation``: also the body-id mask;
        ``tcp_ring`` false: no TCP marker, as for the wrist camera, which would see it between its own fingers;
        ``inset``: detail insets around the gripper where they make a short candidate readable)."""
        world = self._world()
        if self.state is None:
            raise StateError("the render mirror has no state of its scene yet")
        camera = self.camera(spec, width, height)
        image, depth, segments_mask = self._shoot(camera, segmentation)
        # The bodies' own axes, from which the evaluator judges the stage's orientation relationship; never a target
        # orientation (that would hand it the answer it is asked for).
        for name in axes:
            position, orientation = world.pose(name) if name in world.ids else (None, None)
            if position is not None:
                self._draw_triad(image, camera, position, orientation, 0.07, 2)
        numbered = [(n, world.pose(name)[0]) for n, name, _ in set_of_marks(world.scene)] if marks else []
        tcp_position = np.array(self.state.tcp.position)
        planned: tuple[Inset, ...] = ()
        if inset is not None and tcp_ring:
            anchors_px = camera.project(np.array([p for _, p in numbered]).reshape(-1, 3))[0]
            planned = plan_insets(
                camera, {s.id: np.asarray(s.waypoints) for s in segments}, tcp_position, inset, anchors_px
            )
        drawn = overlay.Drawn(camera)
        paths, ink = overlay.draw_paths(image, camera, depth, segments, planned)
        tcp = overlay.draw_tcp(image, camera, tcp_position) if tcp_ring else None
        if tcp is not None:
            drawn.markers.append(tcp)
        anchors = overlay.draw_endpoints(image, paths, camera)
        overlay.label_all(image, drawn, paths, anchors, numbered, ink, [Box(*p.box) for p in planned])
        details = tuple((p, self._draw_inset(p, segments, segmentation, tcp_position)) for p in planned)
        for p, detail in details:
            overlay.paste_inset(image, p, detail.image)
        return View(image, depth, segments_mask, drawn, details)

    def _shoot(self, camera: Camera, segmentation: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The scene through ``camera``: RGB, metric depth and (when asked for) the body-id mask."""
        world = self._world()
        width, height = camera.width, camera.height
        # The mask costs render time: only the legibility benchmark asks for it. The colours do not depend on it.
        flags = pb.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX if segmentation else pb.ER_NO_SEGMENTATION_MASK
        _, _, rgba, depth_buffer, mask = pb.getCameraImage(
            width,
            height,
            camera.view_list,
            camera.projection_list,
            renderer=self._pb_renderer,
            flags=flags,
            physicsClientId=world.client,
        )
        image = np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3])
        buffer = np.array(depth_buffer, dtype=np.float32).reshape(
            height, width
        )  # a copy: composited in place
        segments_mask = np.asarray(mask, dtype=np.int64).reshape(height, width) if segmentation else None
        if self.static is not None:
            image, buffer, segments_mask = composite(self.static.draw(camera), image, buffer, segments_mask)
        return image, camera.depth_from_buffer(buffer), segments_mask  # float32 depth: sub-millimetre here

    def _draw_inset(
        self, planned: Inset, segments: list[Segment], segmentation: bool, tcp_position: np.ndarray
    ) -> View:
        """The inset's own render: the cropped camera, the candidates, the TCP ring and their labels (no marks, no
        axes: the view around it shows those), with its caption and scale bar."""
        camera = planned.camera
        image, depth, mask = self._shoot(camera, segmentation)
        drawn = overlay.Drawn(camera)
        paths, ink = overlay.draw_paths(image, camera, depth, segments)
        tcp = overlay.draw_tcp(image, camera, tcp_position)
        if tcp is not None:
            drawn.markers.append(tcp)
        # A path that leaves the inset is labelled in the view around it: only those that end inside get a label.
        anchors = [
            (marker, at_end) if at_end else (None, False)
            for marker, at_end in overlay.draw_endpoints(image, paths, camera)
        ]
        furniture = overlay.inset_furniture(image, camera, planned, tcp_position)
        overlay.label_all(image, drawn, paths, anchors, [], ink, furniture)
        return View(image, depth, mask, drawn)

    @staticmethod
    def _draw_triad(
        image: np.ndarray,
        camera: Camera,
        position: np.ndarray,
        orientation: np.ndarray,
        length: float,
        thickness: int,
    ) -> None:
        """An RGB x/y/z axis triad of a body at ``position`` (arrows: red x, green y, blue z)."""
        rotation = quat_to_matrix(orientation)
        ends = np.vstack([position, position + length * rotation.T])
        pixels, distances = camera.project(ends)
        if np.any(distances <= 0.05):
            return
        origin = pixels[0]
        for k, rgb in enumerate(((230, 30, 30), (30, 200, 30), (30, 60, 230))):
            tip = pixels[k + 1]
            cv2.arrowedLine(
                image, (round(origin[0]), round(origin[1])), (round(tip[0]), round(tip[1])), rgb, thickness,
                cv2.LINE_AA, tipLength=0.2,
            )  # fmt: skip
