"""A render worker's simulator mirror and the overlays that turn candidates into visual prompts.

The mirror holds the scene once and applies published twin states (poses, joints, jaw) by version; it never
reloads the scene per request. Each candidate is drawn as its projected polyline in its palette colour with its id
at the endpoint; parts hidden behind scene geometry (depth test against the rendered depth buffer) are drawn thin
and dashed; the current TCP and every endpoint are marked.
"""

from __future__ import annotations

import importlib.util
import logging

import cv2
import numpy as np

from shared import palette
from shared.cameras import Camera, ViewSpec
from shared.errors import StateError
from shared.geometry import densify, quat_to_matrix
from shared.imaging import encode_png, put_label, set_of_marks
from shared.messages import AxisGoal, SceneSpec, Segment, TwinState
from shared.sim.bullet import pb
from shared.sim.world import World

log = logging.getLogger("ag.render")
OCCLUSION_MARGIN = 0.015  # metres: a path point this far behind the visible surface counts as hidden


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
        if self.world is not None:
            self.world.close()
        self._pb_renderer, self.renderer_name = pb.ER_TINY_RENDERER, "tiny"
        self.world = World(scene, gravity=False, on_connect=self._choose_renderer)
        self.state = None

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
        if self.world is not None:
            self.world.close()
            self.world = None

    # ------------------------------------------------------------------------------------------ drawing
    def render(
        self,
        spec: ViewSpec,
        width: int,
        height: int,
        segments: list[Segment],
        marks: bool,
        axes: list[str],
        axis_goals: list[AxisGoal] | None = None,
    ) -> bytes:
        world = self._world()
        if self.state is None:
            raise StateError("the render mirror has no state of its scene yet")
        camera = Camera(spec, width, height)
        _, _, rgba, depth_buffer, _ = pb.getCameraImage(
            width,
            height,
            camera.view_list,
            camera.projection_list,
            renderer=self._pb_renderer,
            flags=pb.ER_NO_SEGMENTATION_MASK,
            physicsClientId=world.client,
        )
        image = np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3])
        depth = camera.depth_from_buffer(np.asarray(depth_buffer, dtype=np.float64).reshape(height, width))
        if marks:
            self._draw_marks(image, camera)
        for name in axes:
            position, orientation = world.pose(name) if name in world.ids else (None, None)
            if position is not None:
                self._draw_triad(image, camera, position, orientation, 0.07, 2, solid=True)
        for goal in axis_goals or []:
            if goal.body in world.ids:
                # The target orientation, drawn at the body, thinner and dashed: the evaluator compares the two.
                position, _ = world.pose(goal.body)
                self._draw_triad(image, camera, position, np.array(goal.orientation), 0.09, 1, solid=False)
        for segment in segments:
            self._draw_path(image, camera, depth, segment)
        tcp = np.array(self.state.tcp.position)
        pixels, _ = camera.project(tcp[None, :])
        u, v = pixels[0]
        if 0 <= u < width and 0 <= v < height:
            cv2.circle(image, (round(u), round(v)), 7, (255, 255, 255), 2, cv2.LINE_AA)
            cv2.circle(image, (round(u), round(v)), 9, (0, 0, 0), 1, cv2.LINE_AA)
        for segment in segments:
            self._draw_endpoint(image, camera, segment)
        return encode_png(image)

    def _visible(
        self, camera: Camera, depth: np.ndarray, pixels: np.ndarray, distances: np.ndarray
    ) -> np.ndarray:
        u = np.clip(np.round(pixels[:, 0]).astype(int), 0, camera.width - 1)
        v = np.clip(np.round(pixels[:, 1]).astype(int), 0, camera.height - 1)
        surface = depth[v, u]
        return distances <= surface + OCCLUSION_MARGIN

    def _draw_path(self, image: np.ndarray, camera: Camera, depth: np.ndarray, segment: Segment) -> None:
        points = densify(segment.waypoints, 0.005)
        pixels, distances = camera.project(points)
        in_front = distances > 0.05
        visible = self._visible(camera, depth, pixels, distances) & in_front
        rgb = palette.colour_rgb(segment.id)
        for k in range(len(points) - 1):
            if not (in_front[k] and in_front[k + 1]):
                continue
            a = (round(pixels[k, 0]), round(pixels[k, 1]))
            b = (round(pixels[k + 1, 0]), round(pixels[k + 1, 1]))
            if visible[k] and visible[k + 1]:
                cv2.line(image, a, b, rgb, 3, cv2.LINE_AA)
            elif k % 2 == 0:  # hidden: thin and dashed
                cv2.line(image, a, b, rgb, 1, cv2.LINE_AA)

    def _draw_endpoint(self, image: np.ndarray, camera: Camera, segment: Segment) -> None:
        pixels, distances = camera.project(segment.waypoints[-1][None, :])
        if distances[0] <= 0.05:
            return
        u, v = round(pixels[0, 0]), round(pixels[0, 1])
        rgb = palette.colour_rgb(segment.id)
        cv2.circle(image, (u, v), 6, rgb, -1, cv2.LINE_AA)
        cv2.circle(image, (u, v), 6, (255, 255, 255), 1, cv2.LINE_AA)
        put_label(image, palette.label(segment.id), (u + 8, v - 6), rgb)

    def _draw_marks(self, image: np.ndarray, camera: Camera) -> None:
        world = self._world()
        for number, name, _ in set_of_marks(world.scene):
            position, _ = world.pose(name)
            pixels, distances = camera.project(position[None, :])
            if distances[0] <= 0.05:
                continue
            u, v = round(pixels[0, 0]), round(pixels[0, 1])
            text = str(number)
            (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
            cv2.rectangle(image, (u - 2, v - th - 4), (u + tw + 2, v + 2), (255, 255, 255), -1)
            cv2.rectangle(image, (u - 2, v - th - 4), (u + tw + 2, v + 2), (0, 0, 0), 1)
            cv2.putText(image, text, (u, v - 1), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)

    @staticmethod
    def _draw_triad(
        image: np.ndarray,
        camera: Camera,
        position: np.ndarray,
        orientation: np.ndarray,
        length: float,
        thickness: int,
        solid: bool,
    ) -> None:
        """An RGB x/y/z axis triad at ``position``: solid for the body's axes, dashed for its target orientation."""
        rotation = quat_to_matrix(orientation)
        ends = np.vstack([position, position + length * rotation.T])
        pixels, distances = camera.project(ends)
        if np.any(distances <= 0.05):
            return
        origin = pixels[0]
        for k, rgb in enumerate(((230, 30, 30), (30, 200, 30), (30, 60, 230))):
            tip = pixels[k + 1]
            if solid:
                cv2.arrowedLine(
                    image, (round(origin[0]), round(origin[1])), (round(tip[0]), round(tip[1])), rgb, thickness,
                    cv2.LINE_AA, tipLength=0.2,
                )  # fmt: skip
                continue
            for part in range(0, 10, 2):  # five dashes
                a = origin + (tip - origin) * (part / 10)
                b = origin + (tip - origin) * ((part + 1) / 10)
                cv2.line(
                    image,
                    (round(a[0]), round(a[1])),
                    (round(b[0]), round(b[1])),
                    rgb,
                    thickness + 1,
                    cv2.LINE_AA,
                )
