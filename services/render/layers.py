"""The static layer: the scene's fixed bodies drawn once per camera and composited under every render.

TinyRenderer's time grows with the pixels geometry covers, and a view framed on the workspace is mostly table: in
``ag bench render``'s scene the table alone took half of a framed view's render time (~27 of ~55 ms on these cores).
Bodies that never move (mass 0, not articulated: the table, the pedestal, a board, a maze, the bins) look the same
in every state, so the mirror keeps them in a client of their own and draws them once per camera; the main client
draws them fully transparent (TinyRenderer skips them) and each render takes the nearer of the two depth buffers
pixel by pixel, which is the depth test the single render would have made. A view framed on the workspace keeps
its camera for the whole episode, so its static layer is drawn once per episode; the close-up that follows the TCP
draws its layer once per state. TinyRenderer has no anti-aliasing and no shadows here, so the composite is the
single render's image (``tests/test_legibility.py`` compares them).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from shared.cameras import Camera
from shared.messages import SceneSpec
from shared.sim.bodies import visual_shape
from shared.sim.bullet import connect_direct, pb
from shared.sim.world import World

CACHED_CAMERAS = 24  # eight views framed per episode, and a few states of the close-up


@dataclass(frozen=True)
class Layer:
    rgb: np.ndarray  # (h, w, 3) uint8
    depth: np.ndarray  # (h, w) PyBullet's non-linear depth buffer (1.0: nothing drawn)
    segmentation: np.ndarray  # (h, w) the main world's body ids (-1: nothing)


def static_bodies(scene: SceneSpec) -> list[str]:
    """Bodies that never move: no mass, not a link of another body, no links of their own."""
    parents = {b.joint.parent for b in scene.bodies if b.joint is not None}
    return [b.name for b in scene.bodies if b.mass <= 0 and b.joint is None and b.name not in parents]


class StaticLayer:
    """The static bodies of one scene in a client of their own, drawn per camera on demand and cached."""

    def __init__(self, scene: SceneSpec, world: World) -> None:
        self.client = connect_direct()
        self.names = static_bodies(scene)
        specs = {b.name: b for b in scene.bodies}
        self._main_ids: dict[int, int] = {}
        for name in self.names:
            body = specs[name]
            own = pb.createMultiBody(
                baseMass=0.0,
                baseVisualShapeIndex=visual_shape(self.client, body),
                basePosition=body.pose.position,
                baseOrientation=body.pose.orientation,
                baseInertialFramePosition=list(body.com or (0.0, 0.0, 0.0)),
                physicsClientId=self.client,
            )
            self._main_ids[own] = world.ids[name]
            self._hide(world, name)
        self._cache: OrderedDict[tuple[object, ...], Layer] = OrderedDict()

    @staticmethod
    def _hide(world: World, name: str) -> None:
        """Fully transparent in the main client (every visual shape of the body): TinyRenderer skips it there."""
        pb.changeVisualShape(
            world.ids[name], world.links[name], rgbaColor=[1.0, 1.0, 1.0, 0.0], physicsClientId=world.client
        )

    def close(self) -> None:
        if self.client >= 0:
            pb.disconnect(physicsClientId=self.client)
            self.client = -1

    def draw(self, camera: Camera) -> Layer:
        key = (tuple(camera.view_list), tuple(camera.projection_list), camera.width, camera.height)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        w, h = camera.width, camera.height
        _, _, rgba, depth, mask = pb.getCameraImage(
            w,
            h,
            camera.view_list,
            camera.projection_list,
            renderer=pb.ER_TINY_RENDERER,
            flags=pb.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
            physicsClientId=self.client,
        )
        own = np.asarray(mask, dtype=np.int64).reshape(h, w)
        segmentation = np.full_like(own, -1)
        for mine, theirs in self._main_ids.items():
            segmentation[own == mine] = theirs
        layer = Layer(
            np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[:, :, :3]),
            np.asarray(depth, dtype=np.float32).reshape(h, w),
            segmentation,
        )
        self._cache[key] = layer
        while len(self._cache) > CACHED_CAMERAS:
            self._cache.popitem(last=False)
        return layer


def composite(
    layer: Layer, rgb: np.ndarray, depth: np.ndarray, segmentation: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The nearer of the static layer and the render, per pixel (the render wins ties: it was drawn on top).

    Writes into ``rgb`` and ``depth`` (the render's own arrays): ``np.copyto`` with a mask, no fancy indexing.
    """
    static = layer.depth < depth
    np.copyto(rgb, layer.rgb, where=static[:, :, None])
    np.copyto(depth, layer.depth, where=static)
    if segmentation is not None:
        np.copyto(segmentation, layer.segmentation, where=static)
    return rgb, depth, segmentation
