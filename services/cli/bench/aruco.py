"""``ag bench aruco``: how well the aruco perception source recovers object poses from rendered camera frames.

    ag bench aruco [--tasks all] [--seeds 3] [--cameras all] [--width 640 --height 480] [--supersample 3] [--json]

Every movable body of each task's seeded scene gets a marker texture (``cv2.aruco.generateImageMarker``, a white
quiet zone around it) on its top face: a textured quad drawn by PyBullet's own renderer (TinyRenderer) on a card
0.5 mm thick (the marker's pose says so, as a task file would). Each scene is rendered from the views as written in
the views file (``--cameras``: which of them), and the frames go through one aruco source that has every view as a
calibrated camera (intrinsics and the camera's pose in the robot's Base frame computed from the view, as a
calibration would give them): its detector, its single-view pose chain and its fusion of the cameras that see a
marker. The recovered body poses are compared with the scene's truth.

``detected_rate`` is per view: of the markers that face that camera (the printed face turned less than
``--max-angle`` degrees from the line of sight, the whole square inside the frame and at least 90 % of it unoccluded
in PyBullet's segmentation mask), those its frame's detector found. ``position_error_mm_*`` and
``rotation_error_deg_*`` are per object: the source's one estimate of each body it reports per scene (fused where
two or more cameras found the marker: ``multi_view_*``, else that camera's own: ``single_view_*``).
``per_view_*`` are the single-view poses of every per-view detection, no fusion. A benchmark, not a test.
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
    task_list,
    tool_parser,
)
from services.perception.aruco import ArucoSource, marker_image, marker_in_body
from shared import tasks
from shared.cameras import Camera, ViewSpec, load_views
from shared.config import PROJECT_ROOT
from shared.geometry import invert, matrix_to_quat, pose_matrix, quat_angle, quat_from_yaw
from shared.messages import BodySpec, MarkerSpec, Pose, SceneSpec
from shared.settings.perception import CameraConfig, Extrinsic, Intrinsics, PerceptionConfig
from shared.sim.bullet import pb
from shared.sim.shapes import half_height
from shared.sim.world import World

DICTIONARY = "DICT_4X4_50"
CARD = 0.0005  # the marker's print above the body's face (m): drawn apart from the face, no z-fighting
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
    """The scene with a marker on every movable body that has a top face (ids in body order).

    The marker is printed on a card ``CARD`` thick glued on the face, and its pose says so (as a task file would for
    a real print): before, the quad was drawn 0.5 mm above the pose the source was given, a 0.3 px bias on every
    corner at 1.5 m that the fused poses, accurate to a millimetre, showed as 0.9 mm of height.
    """
    bodies, next_id = [], 0
    for body in scene.bodies:
        side = marker_side(body) if body.mass > 0 and body.joint is None else None
        if side is not None:
            on_card = Pose(position=(0.0, 0.0, half_height(body) + CARD), orientation=(0.0, 0.0, 0.0, 1.0))
            body = body.model_copy(update={"marker": MarkerSpec(id=next_id, size=side, pose=on_card)})
            next_id += 1
        bodies.append(body)
    return scene.model_copy(update={"bodies": bodies})


def intrinsics_of(camera: Camera, supersample: int = 1) -> Intrinsics:
    """The pinhole model of a PyBullet camera rendered at ``supersample`` times and averaged down, as a calibration
    would find it (OpenCV has pixel centres at integer coordinates).

    TinyRenderer samples each pixel at its corner, not its centre: its image is half a rendered pixel right of and
    above an ideal pinhole's (measured on sponge_stacking seed 9, views 1, 2 and 6: the corners' mean offset was
    (+0.56, -0.51) px at 1x, (+0.23, -0.25) at 2x, (+0.16, -0.16) at 3x, against 0.5, 0.25 and 0.17 predicted). A
    calibration of the camera would put that in the principal point, so it is put there.
    """
    f = camera.projection[1, 1] * camera.height / 2
    shift = 0.5 / supersample
    return Intrinsics(
        fx=f,
        fy=f,
        cx=camera.width / 2 - 0.5 + shift,
        cy=camera.height / 2 - 0.5 - shift,
        width=camera.width,
        height=camera.height,
    )


def camera_config(
    camera: Camera, base: np.ndarray, capture: str = "unused", supersample: int = 1
) -> CameraConfig:
    """A camera as its calibration would configure it: intrinsics, and its pose in the robot's Base frame."""
    camera_base = invert(base) @ invert(camera.view) @ GL_TO_CV
    q = matrix_to_quat(camera_base[:3, :3])
    return CameraConfig(
        name=camera.spec.name,
        capture=capture,
        intrinsics=intrinsics_of(camera, supersample),
        extrinsic=Extrinsic(position=tuple(camera_base[:3, 3]), orientation=tuple(float(v) for v in q)),
    )


def source_for(cameras: list[Camera], base: np.ndarray, supersample: int = 1) -> ArucoSource:
    """The aruco source of a cell with these calibrated cameras (their frames rendered at ``supersample``)."""
    config = PerceptionConfig(
        name="bench",
        source="aruco",
        cameras=[camera_config(camera, base, supersample=supersample) for camera in cameras],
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
            pose = self.body_pose(body.name) @ marker_in_body(body, marker)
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
        return {"per_view_large_markers": 0}
    return {
        "per_view_large_markers": int(keep.sum()),
        "per_view_large_position_error_mm_p95": round(
            float(np.percentile(np.asarray(position)[keep], 95)), 2
        ),
        "per_view_large_rotation_error_deg_p95": round(
            float(np.percentile(np.asarray(rotation)[keep], 95)), 2
        ),
    }


def _stats(values: list[float], digits: int = 2) -> tuple[float | None, float | None]:
    """Median and 95th percentile (None for no values)."""
    if not values:
        return None, None
    return round(float(np.median(values)), digits), round(float(np.percentile(values, 95)), digits)


def _errors(pose: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Position (mm) and rotation (degrees) error of a 4x4 pose against the truth."""
    position = float(np.linalg.norm(pose[:3, 3] - truth[:3, 3])) * 1000
    rotation = math.degrees(quat_angle(matrix_to_quat(pose[:3, :3]), matrix_to_quat(truth[:3, :3])))
    return position, rotation


class Tally:
    """What the bench counts: per-view detections of facing markers, and the source's per-object estimates."""

    def __init__(self) -> None:
        self.facing = self.detected = self.view_confident = 0
        self.sides: list[float] = []
        self.view_position: list[float] = []  # each detection's own single-view pose
        self.view_rotation: list[float] = []
        self.objects: dict[str, list[float]] = {"multi": [], "single": []}  # cameras that saw it: 2+, 1
        self.object_position: dict[str, list[float]] = {"multi": [], "single": []}
        self.object_rotation: dict[str, list[float]] = {"multi": [], "single": []}

    def add_scene(
        self,
        marked: MarkedWorld,
        source: ArucoSource,
        cameras: list[Camera],
        images: list[np.ndarray],
        masks: list[np.ndarray],
        max_angle: float,
    ) -> None:
        scene = marked.scene
        detections = source.detect(images)
        for index, camera in enumerate(cameras):
            found = {d.id: d for d in detections[index]}
            for body in scene.bodies:
                side = marked.faces(camera, body, masks[index], max_angle)
                if side is None or body.marker is None:
                    continue
                self.facing += 1
                detection = found.get(body.marker.id)
                if detection is None:
                    continue
                self.detected += 1
                self.sides.append(side)
                self.view_confident += (
                    detection.side_px >= source.config.min_side_px and detection.reprojection_px <= 1.0
                )
                _, _, marker_body = source.markers[detection.id]
                world_body = (
                    source.cameras[index].world_camera @ detection.camera_marker @ invert(marker_body)
                )
                position, rotation = _errors(world_body, marked.body_pose(body.name))
                self.view_position.append(position)
                self.view_rotation.append(rotation)
        ids = {body.name: body.marker.id for body in scene.bodies if body.marker is not None}
        for observed in source.frame(detections, 0.0).poses:
            seen_by = sum(any(d.id == ids[observed.body] for d in found) for found in detections)
            kind = "multi" if seen_by >= 2 else "single"
            position, rotation = _errors(
                pose_matrix(observed.pose.position, observed.pose.orientation),
                marked.body_pose(observed.body),
            )
            self.objects[kind].append(observed.confidence)
            self.object_position[kind].append(position)
            self.object_rotation[kind].append(rotation)

    def result(self) -> dict[str, Any]:
        every_position = self.object_position["multi"] + self.object_position["single"]
        every_rotation = self.object_rotation["multi"] + self.object_rotation["single"]
        position, rotation = _stats(every_position), _stats(every_rotation)
        view_position, view_rotation = _stats(self.view_position), _stats(self.view_rotation)
        result: dict[str, Any] = {
            "detected_rate": round(self.detected / self.facing, 4) if self.facing else None,
            "position_error_mm_p95": position[1],
            "rotation_error_deg_p95": rotation[1],
            "position_error_mm_median": position[0],
            "rotation_error_deg_median": rotation[0],
            "objects": len(every_position),
            "objects_confident": sum(c >= 0.5 for kind in self.objects.values() for c in kind),
        }
        for kind in ("multi", "single"):
            kind_position, kind_rotation = (
                _stats(self.object_position[kind]),
                _stats(self.object_rotation[kind]),
            )
            result[f"{kind}_view_objects"] = len(self.object_position[kind])
            result[f"{kind}_view_position_error_mm_median_p95"] = list(kind_position)
            result[f"{kind}_view_rotation_error_deg_median_p95"] = list(kind_rotation)
        result.update(
            {
                "per_view_position_error_mm_median": view_position[0],
                "per_view_position_error_mm_p95": view_position[1],
                "per_view_rotation_error_deg_median": view_rotation[0],
                "per_view_rotation_error_deg_p95": view_rotation[1],
                "per_view_confident_rate": round(self.view_confident / self.facing, 4)
                if self.facing
                else None,
                # The single-view errors of the markers at least LARGE_PX pixels a side (closer, or printed larger).
                **_large(self.sides, self.view_position, self.view_rotation),
                "marker_side_px_median": round(float(np.median(self.sides)), 1) if self.sides else None,
                "facing": self.facing,
                "detected": self.detected,
                "over": {
                    "detected_rate": "per view: markers facing the camera that its frame's detector found",
                    "position_error_mm_p95": "per object: the source's one estimate of each body per scene, "
                    "fused from every camera that found its marker (multi_view), else that camera's own "
                    "(single_view)",
                    "per_view_position_error_mm_p95": "per view: each detection's single-view pose, no fusion",
                },
            }
        )
        return result


def measure(
    task_names: list[str],
    seeds: int,
    views: dict[int, ViewSpec],
    width: int,
    height: int,
    max_angle: float,
    supersample: int = 3,
) -> dict[str, Any]:
    """The views are the cell's cameras, all calibrated and all in the one aruco source."""
    tally = Tally()
    base = pose_matrix((0.0, -0.34, 0.7), quat_from_yaw(-math.pi / 2))
    cameras = [Camera(spec.model_copy(update={"framing": "fixed"}), width, height) for spec in views.values()]
    with tempfile.TemporaryDirectory(prefix="ag-aruco-") as tmp:
        for name in task_names:
            for seed in range(seeds):
                scene = with_markers(tasks.load_task(name).reset(seed))
                marked = MarkedWorld(scene, Path(tmp))
                try:
                    frames = [marked.render(camera, supersample) for camera in cameras]
                    source = source_for(cameras, base, supersample)
                    source.set_scene(scene)
                    tally.add_scene(
                        marked, source, cameras, [f[0] for f in frames], [f[1] for f in frames], max_angle
                    )
                finally:
                    marked.close()
    return {
        **tally.result(),
        "cameras": [spec.name for spec in views.values()],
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
    parser.add_argument(
        "--cameras",
        default="all",
        help="comma-separated view ids of the views file that are the cell's cameras, or all",
    )
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.width < 64 or args.height < 64:
        parser.error("--seeds >= 1, --width and --height >= 64")

    def body() -> int:
        config = load_config(args)[0]
        names = task_list(args.tasks)  # an unknown name fails here, with its message
        views = load_views(PROJECT_ROOT / config.render.views_file)
        if args.cameras != "all":
            try:
                wanted = [int(v) for v in args.cameras.split(",")]
            except ValueError:
                parser.error(f"--cameras: comma-separated view ids or all, not {args.cameras!r}")
            unknown = [v for v in wanted if v not in views]
            if unknown:
                parser.error(
                    f"--cameras: no view {unknown[0]} in {config.render.views_file} ({sorted(views)})"
                )
            views = {v: views[v] for v in wanted}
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
