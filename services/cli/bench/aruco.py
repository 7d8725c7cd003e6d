"""``ag bench aruco``: how well the aruco perception source recovers object poses from rendered camera frames.

    ag bench aruco [--tasks all] [--seeds 3] [--width 640 --height 480] [--json]

Every movable body of each task's seeded scene gets a marker texture (``cv2.aruco.generateImageMarker``, a white
quiet zone around it) on its top face: a textured quad drawn by PyBullet's own renderer (TinyRenderer), 0.5 mm above
the face. Each scene is rendered from the eight views as written in the views file, the frames go through the aruco
source's own detector and pose chain (intrinsics and the camera's pose in the robot's Base frame computed from the
view, as a calibration would give them), and the recovered body poses are compared with the scene's truth.

``detected_rate`` counts the markers that face a camera: the printed face turned less than ``--max-angle`` degrees
from the line of sight, the whole square inside the frame and at least 90 % of it unoccluded (PyBullet's
segmentation mask); the errors are over every detection of those markers. A benchmark, not a test.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    add_config_args,
    load_config,
    print_result,
    run,
    tool_parser,
)
from services.perception.aruco import ArucoSource, marker_image, marker_in_body
from services.perception.config import Extrinsic, Intrinsics, PerceptionConfig
from shared import tasks
from shared.cameras import Camera, ViewSpec, load_views
from shared.config import PROJECT_ROOT
from shared.geometry import invert, matrix_to_quat, pose_matrix, quat_angle, quat_from_yaw
from shared.messages import BodySpec, MarkerSpec, SceneSpec
from shared.sim.bullet import pb
from shared.sim.world import World

DICTIONARY = "DICT_4X4_50"
MARKER_PX, BORDER_PX = 240, 40  # texture: the black square and the white quiet zone around it
GL_TO_CV = np.diag(
    [1.0, -1.0, -1.0, 1.0]
)  # OpenGL camera axes (y up, looking along -z) to OpenCV's (y down, z ahead)
TARGETS = {"detected_rate": 0.95, "position_error_mm_p95": 5.0, "rotation_error_deg_p95": 2.0}


def marker_side(body: BodySpec) -> float | None:
    """A marker that fits on the body's top face (None: no flat top to print on)."""
    shape = body.envelope if body.shape == "compound" else body.shape
    if shape == "sphere":
        return None
    footprint = min(body.size[0], body.size[1]) if shape in ("box", "mesh") else 1.2 * body.size[0]
    return float(np.clip(0.7 * footprint, 0.02, 0.06))


def with_markers(scene: SceneSpec) -> SceneSpec:
    """The scene with a marker on every movable body that has a top face (ids in body order)."""
    bodies, next_id = [], 0
    for body in scene.bodies:
        side = marker_side(body) if body.mass > 0 and body.joint is None else None
        if side is not None:
            body = body.model_copy(update={"marker": MarkerSpec(id=next_id, size=side)})
            next_id += 1
        bodies.append(body)
    return scene.model_copy(update={"bodies": bodies})


def intrinsics_of(camera: Camera) -> Intrinsics:
    """The pinhole model of a PyBullet camera (pixel centres at integer coordinates, as OpenCV has them)."""
    f = camera.projection[1, 1] * camera.height / 2
    return Intrinsics(
        fx=f,
        fy=f,
        cx=camera.width / 2 - 0.5,
        cy=camera.height / 2 - 0.5,
        width=camera.width,
        height=camera.height,
    )


def source_for(camera: Camera, base: np.ndarray) -> ArucoSource:
    """The aruco source as a calibration of this camera would configure it."""
    camera_base = invert(base) @ invert(camera.view) @ GL_TO_CV
    q = matrix_to_quat(camera_base[:3, :3])
    config = PerceptionConfig(
        name="bench",
        source="aruco",
        capture="unused",
        intrinsics=intrinsics_of(camera),
        extrinsic=Extrinsic(position=tuple(camera_base[:3, 3]), orientation=tuple(float(v) for v in q)),
        dictionary=DICTIONARY,
    )
    return ArucoSource(config)


class MarkedWorld:
    """A scene's world with textured marker quads on its bodies, rendered by PyBullet's TinyRenderer."""

    def __init__(self, scene: SceneSpec, folder: Path) -> None:
        self.scene = scene
        self.world = World(scene)
        self.quads: dict[int, int] = {}  # marker id -> quad body id
        client = self.world.client
        for body in scene.bodies:
            marker = body.marker
            if marker is None:
                continue
            path = folder / f"marker{marker.id}.png"
            cv2.imwrite(str(path), marker_image(DICTIONARY, marker.id, MARKER_PX, BORDER_PX))
            texture = pb.loadTexture(str(path), physicsClientId=client)
            half = marker.size * (MARKER_PX + 2 * BORDER_PX) / MARKER_PX / 2
            # uv (0, 0) is the image's bottom-left in PyBullet's textures: the marker's top-left corner at (-x, +y).
            shape = pb.createVisualShape(
                pb.GEOM_MESH,
                vertices=[[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]],
                indices=[0, 1, 2, 0, 2, 3],
                uvs=[[0, 0], [1, 0], [1, 1], [0, 1]],
                normals=[[0.0, 0.0, 1.0]] * 4,
                physicsClientId=client,
            )
            lift = pose_matrix((0.0, 0.0, 0.0005), (0.0, 0.0, 0.0, 1.0))  # above the face: no z-fighting
            pose = self.body_pose(body.name) @ marker_in_body(body, marker) @ lift
            quad = pb.createMultiBody(
                0,
                -1,
                shape,
                pose[:3, 3].tolist(),
                matrix_to_quat(pose[:3, :3]).tolist(),
                physicsClientId=client,
            )
            pb.changeVisualShape(
                quad, -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1], physicsClientId=client
            )
            self.quads[marker.id] = quad

    def body_pose(self, name: str) -> np.ndarray:
        return pose_matrix(*self.world.pose(name))

    def render(self, camera: Camera, supersample: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """The BGR frame and the segmentation mask (body ids). ``supersample``: the colours rendered at that many
        times the resolution and averaged down (what a sensor's pixels do: TinyRenderer samples one point per
        pixel, its edges step by whole pixels)."""
        if supersample > 1:
            big = Camera(camera.spec, camera.width * supersample, camera.height * supersample)
            image, _ = self.render(big)
            _, mask = self.render(camera)
            size = (camera.width, camera.height)
            return cv2.resize(image, size, interpolation=cv2.INTER_AREA), mask
        _, _, rgba, _, mask = pb.getCameraImage(
            camera.width,
            camera.height,
            camera.view_list,
            camera.projection_list,
            renderer=pb.ER_TINY_RENDERER,
            flags=pb.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
            physicsClientId=self.world.client,
        )
        image = np.asarray(rgba, dtype=np.uint8).reshape(camera.height, camera.width, 4)[:, :, 2::-1]
        ids = np.asarray(mask, dtype=np.int64).reshape(camera.height, camera.width)
        return np.ascontiguousarray(image), np.where(ids >= 0, ids & ((1 << 24) - 1), -1)

    def faces(self, camera: Camera, body: BodySpec, mask: np.ndarray, max_angle: float) -> float | None:
        """The side (pixels) of a marker that faces the camera: turned less than ``max_angle`` from the line of
        sight, fully in the frame, at least 90 % of its black square's area unoccluded; None for any other."""
        marker = body.marker
        if marker is None:
            return None
        pose = self.body_pose(body.name) @ marker_in_body(body, marker)
        eye = np.asarray(camera.spec.eye)
        sight = eye - pose[:3, 3]
        if math.degrees(math.acos(float(pose[:3, 2] @ sight / np.linalg.norm(sight)))) > max_angle:
            return None
        h = marker.size / 2
        corners = (pose @ np.array([[-h, h, 0, 1], [h, h, 0, 1], [h, -h, 0, 1], [-h, -h, 0, 1]]).T).T[:, :3]
        pixels, depth = camera.project(corners)
        if (depth <= 0).any() or (pixels < 0).any() or (pixels[:, 0] >= camera.width).any():
            return None
        if (pixels[:, 1] >= camera.height).any():
            return None
        area = 0.5 * abs(float(np.cross(pixels[2] - pixels[0], pixels[3] - pixels[1])))
        inner = area  # the black square, as projected
        visible = (
            float((mask == self.quads[marker.id]).sum()) * (MARKER_PX / (MARKER_PX + 2 * BORDER_PX)) ** 2
        )
        if visible < 0.9 * inner:
            return None
        return float(np.linalg.norm(np.roll(pixels, 1, axis=0) - pixels, axis=1).mean())

    def close(self) -> None:
        self.world.close()


LARGE_PX = 30.0


def _large(sides: list[float], position: list[float], rotation: list[float]) -> dict[str, Any]:
    keep = np.asarray(sides) >= LARGE_PX
    if not keep.any():
        return {"large_markers": 0}
    return {
        "large_markers": int(keep.sum()),
        "large_position_error_mm_p95": round(float(np.percentile(np.asarray(position)[keep], 95)), 2),
        "large_rotation_error_deg_p95": round(float(np.percentile(np.asarray(rotation)[keep], 95)), 2),
    }


def measure(
    task_names: list[str],
    seeds: int,
    views: dict[int, ViewSpec],
    width: int,
    height: int,
    max_angle: float,
    supersample: int = 3,
) -> dict[str, Any]:
    facing = detected = confident = 0
    sides: list[float] = []
    position_errors: list[float] = []
    rotation_errors: list[float] = []
    base = pose_matrix((0.0, -0.34, 0.7), quat_from_yaw(-math.pi / 2))
    with tempfile.TemporaryDirectory(prefix="ag-aruco-") as tmp:
        for name in task_names:
            for seed in range(seeds):
                scene = with_markers(tasks.load_task(name).reset(seed))
                marked = MarkedWorld(scene, Path(tmp))
                try:
                    for spec in views.values():
                        camera = Camera(spec.model_copy(update={"framing": "fixed"}), width, height)
                        image, mask = marked.render(camera, supersample)
                        source = source_for(camera, base)
                        source.set_scene(scene)
                        seen = {p.body: p for p in source.observe(image, 0.0).poses}
                        for body in scene.bodies:
                            side = marked.faces(camera, body, mask, max_angle)
                            if side is None:
                                continue
                            facing += 1
                            observed = seen.get(body.name)
                            if observed is None:
                                continue
                            detected += 1
                            sides.append(side)
                            confident += observed.confidence >= 0.5
                            truth = marked.body_pose(body.name)
                            position_errors.append(
                                float(np.linalg.norm(np.array(observed.pose.position) - truth[:3, 3])) * 1000
                            )
                            rotation_errors.append(
                                math.degrees(
                                    quat_angle(observed.pose.orientation, matrix_to_quat(truth[:3, :3]))
                                )
                            )
                finally:
                    marked.close()
    return {
        "detected_rate": round(detected / facing, 4) if facing else None,
        "position_error_mm_p95": round(float(np.percentile(position_errors, 95)), 2)
        if position_errors
        else None,
        "rotation_error_deg_p95": round(float(np.percentile(rotation_errors, 95)), 2)
        if rotation_errors
        else None,
        "position_error_mm_median": round(float(np.median(position_errors)), 2) if position_errors else None,
        "rotation_error_deg_median": round(float(np.median(rotation_errors)), 2) if rotation_errors else None,
        "confident_rate": round(confident / facing, 4) if facing else None,
        # The same errors for the markers at least LARGE_PX pixels a side (closer, or printed larger).
        **_large(sides, position_errors, rotation_errors),
        "marker_side_px_median": round(float(np.median(sides)), 1) if sides else None,
        "facing": facing,
        "detected": detected,
        "renders": len(task_names) * seeds * len(views),
        "resolution": f"{width}x{height}",
        "supersample": supersample,
    }


def main(argv: list[str], prog: str) -> int:
    parser = tool_parser(prog, __doc__)
    add_config_args(parser)
    parser.add_argument("--tasks", default="all", help="comma-separated task names, or all")
    parser.add_argument("--seeds", type=int, default=3, help="scenes per task (seeds 0..N-1)")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument(
        "--max-angle", type=float, default=60.0, help="a marker faces a camera within this, degrees"
    )
    parser.add_argument(
        "--supersample",
        type=int,
        default=3,
        help="render at N x the resolution, averaged down to it (1: off)",
    )
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.width < 64 or args.height < 64:
        parser.error("--seeds >= 1, --width and --height >= 64")

    def body() -> int:
        config = load_config(args)[0]
        names = tasks.task_names() if args.tasks == "all" else [t.strip() for t in args.tasks.split(",")]
        for name in names:
            tasks.load_task(name)  # an unknown name fails here, with its message
        views = load_views(PROJECT_ROOT / config.render.views_file)
        result = measure(names, args.seeds, views, args.width, args.height, args.max_angle, args.supersample)
        result["targets"] = TARGETS
        print_result(result, args.json)
        met = (
            result["detected_rate"] is not None
            and result["detected_rate"] >= TARGETS["detected_rate"]
            and result["position_error_mm_p95"] <= TARGETS["position_error_mm_p95"]
            and result["rotation_error_deg_p95"] <= TARGETS["rotation_error_deg_p95"]
        )
        return EXIT_OK if met else EXIT_FAILED

    return run(prog, body)
