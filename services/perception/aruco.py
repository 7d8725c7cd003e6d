"""The ``aruco`` perception source: square fiducials on the objects, seen by calibrated cameras (OpenCV's cv2.aruco).

Per frame of each camera: ``cv2.aruco.ArucoDetector`` finds the markers (in the frame enlarged ``upsample`` times,
so that small ones are found), their corners are refined on the frame's edges, ``cv2.solvePnP`` with
``SOLVEPNP_IPPE_SQUARE`` gives each marker's poses in the camera frame from its known side, and the object's pose in
the world follows from the chain ``world <- Base (the robot's) <- camera (extrinsic) <- marker <- object`` (the
marker's pose on the object is in the task file, ``[[objects]] marker``). A marker that two or more cameras see is
posed from all their corners at once (``fusion.py``); one that a single camera sees keeps that camera's pose, at
``single_view_confidence`` when the source has several cameras. A marker smaller than ``min_side_px`` or with a
reprojection error over a pixel is reported with low confidence: the twin ignores it by default.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from services.perception.fusion import View, fuse, marker_points
from shared.errors import ConfigError
from shared.geometry import invert, matrix_pose, matrix_to_quat, pose_matrix, quat_from_yaw
from shared.messages import BodySpec, MarkerSpec, ObservedPose, PerceptionFrame, Pose, SceneSpec
from shared.settings.perception import CameraConfig, Extrinsic, Intrinsics, PerceptionConfig
from shared.sim.shapes import half_height

LOW_CONFIDENCE = 0.3
AMBIGUITY = 3.0  # two poses whose reprojection errors are within this factor are told apart by the prior


@dataclass(frozen=True)
class Detection:
    """One marker in one image: its id, its pose in the (OpenCV) camera frame, how large and how well it fits."""

    id: int
    camera_marker: np.ndarray  # 4x4, the single-view pose (IPPE's, the upright prior on its ambiguity)
    side_px: float
    reprojection_px: float
    corners: np.ndarray  # 4x2, refined (pixels, cv2.aruco's order)
    candidates: tuple[np.ndarray, ...]  # 4x4 each: IPPE's poses in the camera frame (both, when it gives two)


def dictionary(name: str) -> cv2.aruco.Dictionary:
    if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        raise ConfigError(
            f"perception dictionary {name!r} is not a cv2.aruco predefined dictionary (DICT_4X4_50, ...)"
        )
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def marker_image(dictionary_name: str, marker_id: int, pixels: int, border: int) -> np.ndarray:
    """A printable marker: the black square of ``pixels`` with a white ``border`` (quiet zone) around it."""
    square = cv2.aruco.generateImageMarker(dictionary(dictionary_name), marker_id, pixels)
    return cv2.copyMakeBorder(square, border, border, border, border, cv2.BORDER_CONSTANT, value=255)


def marker_in_body(body: BodySpec, marker: MarkerSpec) -> np.ndarray:
    """The marker's frame in the body's frame (default: centred on the top face, printed face up, x along x)."""
    if marker.pose is not None:
        return pose_matrix(marker.pose.position, marker.pose.orientation)
    return pose_matrix((0.0, 0.0, half_height(body)), (0.0, 0.0, 0.0, 1.0))


def base_in_world(config: PerceptionConfig) -> np.ndarray:
    return pose_matrix(config.base_position, quat_from_yaw(math.radians(config.base_yaw_deg)))


def camera_in_base(extrinsic: Extrinsic) -> np.ndarray:
    return pose_matrix(extrinsic.position, extrinsic.orientation)


class ArucoDetector:
    """Finds markers in an image and estimates their poses in the camera frame."""

    def __init__(self, dictionary_name: str, intrinsics: Intrinsics, upsample: int = 1) -> None:
        parameters = cv2.aruco.DetectorParameters()
        # The corners are refined here (``_refine``): the pose's accuracy is the corners' accuracy.
        parameters.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        # A marker's bits are read from its perspective-corrected image: 8 px per cell (default 4) and the outer 30 %
        # of each cell ignored (default 13 %) read the blurred cells of a small marker right (measured on frames of
        # other seeds than the bench's: 109 -> 116 of 131 facing markers found without upsampling, 131 with
        # ``upsample`` 2).
        parameters.perspectiveRemovePixelPerCell = 8
        parameters.perspectiveRemoveIgnoredMarginPerCell = 0.3
        self.upsample = upsample
        self.detector = cv2.aruco.ArucoDetector(dictionary(dictionary_name), parameters)
        self.intrinsics = intrinsics
        self.camera_matrix = np.array(
            [[intrinsics.fx, 0.0, intrinsics.cx], [0.0, intrinsics.fy, intrinsics.cy], [0.0, 0.0, 1.0]]
        )
        self.distortion = np.asarray(intrinsics.distortion, dtype=np.float64)

    def detect(
        self, image: np.ndarray, sizes: dict[int, float], up: np.ndarray | None = None
    ) -> list[Detection]:
        """Markers of known ``sizes`` (id -> side, metres) in a BGR or grey image; unknown ids are ignored.

        ``up``: the direction (camera frame) printed faces are expected to turn to. A small square seen nearly face
        on has two poses that fit its corners almost equally (IPPE's two solutions, mirrored about the line of
        sight); where their errors are within a factor of ``AMBIGUITY``, the one facing nearer ``up`` is taken.
        """
        intrinsics = self.intrinsics
        size = (intrinsics.width, intrinsics.height)
        if None not in size and (image.shape[1], image.shape[0]) != size:
            raise ConfigError(
                f"a {image.shape[1]}x{image.shape[0]} frame from a camera calibrated at "
                f"{intrinsics.width}x{intrinsics.height}: recalibrate, or set the capture's resolution"
            )
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        scale = self.upsample
        if scale > 1:
            # The frame's information is the same; the detector's contour, threshold and bit sampling steps work in
            # whole pixels, and on a 2-3 px cell they lose the marker (cv2.aruco has no sub-pixel detection).
            large = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
            corners, ids, _ = self.detector.detectMarkers(large)
            # Back to the frame's pixels (pixel centres at integer coordinates in both).
            corners = [(quad + 0.5) / scale - 0.5 for quad in corners]
        else:
            corners, ids, _ = self.detector.detectMarkers(grey)
        found: list[Detection] = []
        if ids is None:
            return found
        for quad, marker_id in zip(corners, ids.ravel(), strict=True):
            side = sizes.get(int(marker_id))
            if side is None:
                continue
            quad = self._refine(grey, quad)
            points = marker_points(side)
            image_points = quad.reshape(4, 2).astype(np.float64)
            count, rvecs, tvecs, errors = cv2.solvePnPGeneric(
                points, image_points, self.camera_matrix, self.distortion, flags=cv2.SOLVEPNP_IPPE_SQUARE
            )
            if not count:
                continue
            best = int(np.argmin(np.ravel(errors)))
            if up is not None and count > 1:
                ranked = np.argsort(np.ravel(errors))
                first, second = (float(np.ravel(errors)[i]) for i in ranked[:2])
                if second <= AMBIGUITY * max(first, 1e-6):
                    normals = [cv2.Rodrigues(rvecs[i])[0][:, 2] for i in ranked[:2]]
                    best = int(ranked[int(np.argmax([n @ up for n in normals]))])
            rvec, tvec = rvecs[best], tvecs[best]
            projected, _ = cv2.projectPoints(points, rvec, tvec, self.camera_matrix, self.distortion)
            error = float(np.linalg.norm(projected.reshape(4, 2) - image_points, axis=1).max())
            poses = [_matrix(rvecs[i], tvecs[i]) for i in np.argsort(np.ravel(errors))]
            side_px = float(np.linalg.norm(np.roll(image_points, 1, axis=0) - image_points, axis=1).mean())
            found.append(
                Detection(int(marker_id), _matrix(rvec, tvec), side_px, error, image_points, tuple(poses))
            )
        return found

    @staticmethod
    def _refine(grey: np.ndarray, quad: np.ndarray) -> np.ndarray:
        """Corners where the square's four edges meet, each edge a line fitted to sub-pixel edge points.

        The detector's corners come from the dark region's pixel contour: on a 20-pixel marker they were off by up
        to 1.7 px, which made its distance wrong by 2-6 % (26 mm at 1.5 m); OpenCV's own sub-pixel refinement did
        not change that here, and its AprilTag refinement lost a third of the markers. Along each edge, the
        steepest dark-to-bright step of the intensity profile across it is found to a fraction of a pixel.
        """
        corners = quad.reshape(4, 2).astype(np.float64)
        centre = corners.mean(axis=0)
        image = grey.astype(np.float32)
        offsets = np.arange(-3.0, 3.0001, 0.25)
        lines = []
        for k in range(4):
            a, b = corners[k], corners[(k + 1) % 4]
            along = (b - a) / (np.linalg.norm(b - a) or 1.0)
            normal = np.array([-along[1], along[0]])
            if normal @ ((a + b) / 2 - centre) < 0:
                normal = -normal  # outward: dark inside, bright quiet zone outside
            points = []
            for fraction in np.linspace(0.15, 0.85, 12):
                base = a + fraction * (b - a)
                samples = base + offsets[:, None] * normal
                profile = cv2.remap(
                    image,
                    samples[:, 0].astype(np.float32).reshape(1, -1),
                    samples[:, 1].astype(np.float32).reshape(1, -1),
                    cv2.INTER_LINEAR,
                ).ravel()
                step = np.diff(profile)
                i = int(np.argmax(step))
                if step[i] <= 8.0:
                    continue  # no clear edge here (occluded, blurred)
                shift = 0.0
                if 0 < i < len(step) - 1:
                    left, mid, right = step[i - 1], step[i], step[i + 1]
                    denominator = left - 2 * mid + right
                    shift = 0.5 * (left - right) / denominator if denominator != 0 else 0.0
                t = (offsets[i] + offsets[i + 1]) / 2 + shift * 0.25
                points.append(base + t * normal)
            if len(points) < 4:
                return quad  # too few edge points: keep the detector's corners
            vx, vy, x0, y0 = cv2.fitLine(
                np.array(points, dtype=np.float32), cv2.DIST_HUBER, 0, 0.01, 0.01
            ).ravel()
            lines.append((np.array([x0, y0], dtype=np.float64), np.array([vx, vy], dtype=np.float64)))
        refined = np.empty((4, 2))
        for k in range(4):
            # Corner k is where the edge before it (k-1 -> k) meets the edge after it (k -> k+1).
            (p1, d1), (p2, d2) = lines[(k - 1) % 4], lines[k]
            matrix = np.array([d1, -d2]).T
            if abs(np.linalg.det(matrix)) < 1e-6:
                return quad
            s1, _ = np.linalg.solve(matrix, p2 - p1)
            refined[k] = p1 + s1 * d1
        if np.linalg.norm(refined - corners, axis=1).max() > 3.0:
            return quad  # a refinement that wandered off is worse than none
        return refined.reshape(1, 4, 2).astype(np.float32)


def _matrix(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    transform = np.eye(4)
    transform[:3, :3] = cv2.Rodrigues(rvec)[0]
    transform[:3, 3] = np.ravel(tvec)
    return transform


class SourceCamera:
    """One camera of the source: its detector, its pose in the world and its ``cv2.VideoCapture``."""

    def __init__(self, config: CameraConfig, source: PerceptionConfig) -> None:
        self.config = config
        self.detector = ArucoDetector(source.dictionary, config.intrinsics, source.upsample)
        self.world_camera = base_in_world(source) @ camera_in_base(config.extrinsic)
        self.capture: cv2.VideoCapture | None = None

    def open(self, source_name: str) -> cv2.VideoCapture:
        capture = self.capture
        if capture is None or not capture.isOpened():
            target = self.config.capture
            capture = cv2.VideoCapture(target if isinstance(target, int) else str(target))
            if not capture.isOpened():
                raise ConfigError(
                    f"perception source {source_name!r}, camera {self.config.name!r}: "
                    f"cv2.VideoCapture cannot open {target!r}"
                )
            self.capture = capture
        return capture

    def close(self) -> None:
        if self.capture is not None:
            self.capture.release()
            self.capture = None


class ArucoSource:
    """Observed object poses from camera frames: the markers of the scene's bodies, through the calibration."""

    def __init__(self, config: PerceptionConfig) -> None:
        if config.source != "aruco":
            raise ConfigError(f"perception source {config.name!r} is a {config.source} source, not aruco")
        self.config = config
        self.cameras = [SourceCamera(camera, config) for camera in config.camera_list()]
        self.markers: dict[int, tuple[str, float, np.ndarray]] = {}  # id -> (body, side, marker in body)
        self.episode_id = ""
        self._seq = 0

    def set_scene(self, scene: SceneSpec, episode_id: str = "") -> None:
        """The bodies to look for: every body of the scene that carries a marker."""
        markers: dict[int, tuple[str, float, np.ndarray]] = {}
        for body in scene.bodies:
            if body.marker is None:
                continue
            if body.marker.id in markers:
                raise ConfigError(
                    f"marker id {body.marker.id} is on both {markers[body.marker.id][0]} and {body.name}"
                )
            markers[body.marker.id] = (body.name, body.marker.size, marker_in_body(body, body.marker))
        self.markers = markers
        self.episode_id = episode_id

    def detect(self, images: Sequence[np.ndarray | None]) -> list[list[Detection]]:
        """Each camera's detections of the scene's markers (one image per camera, None for a camera without one)."""
        if len(images) != len(self.cameras):
            raise ValueError(f"{len(images)} images for {len(self.cameras)} cameras")
        sizes = {marker_id: side for marker_id, (_, side, _) in self.markers.items()}
        found = []
        for camera, image in zip(self.cameras, images, strict=True):
            if image is None:
                found.append([])
                continue
            # Markers are printed on top faces (the default): world up, in the camera frame.
            up = camera.world_camera[:3, :3].T @ np.array([0.0, 0.0, 1.0]) if self.config.upright else None
            found.append(camera.detector.detect(image, sizes, up))
        return found

    def observe(self, images: Sequence[np.ndarray | None], stamp: float) -> PerceptionFrame:
        """The observations in one frame of each camera: each known marker's body, posed in the world."""
        return self.frame(self.detect(images), stamp)

    def frame(self, detections: Sequence[Sequence[Detection]], stamp: float) -> PerceptionFrame:
        """The observations from every camera's detections: fused where two or more cameras see a marker."""
        seen: dict[int, list[tuple[int, Detection]]] = {}
        for index, found in enumerate(detections):
            for detection in found:
                seen.setdefault(detection.id, []).append((index, detection))
        poses = []
        several = len(self.cameras) > 1
        for marker_id, sightings in sorted(seen.items()):
            body, side, marker_body = self.markers[marker_id]
            world_marker, confident = self._fused(side, sightings)
            confidence = 1.0 if confident else LOW_CONFIDENCE
            if world_marker is None:
                # One camera (or cameras that disagree): the best-fitting single view's own pose.
                index, detection = min(sightings, key=lambda s: s[1].reprojection_px)
                world_marker = self.cameras[index].world_camera @ detection.camera_marker
                confident = detection.side_px >= self.config.min_side_px and detection.reprojection_px <= 1.0
                single = self.config.single_view_confidence if several else 1.0
                confidence = single if confident else min(single, LOW_CONFIDENCE)
            position, orientation = matrix_pose(world_marker @ invert(marker_body))
            poses.append(
                ObservedPose(
                    body=body,
                    pose=Pose(position=tuple(position), orientation=tuple(orientation)),
                    confidence=confidence,
                )
            )
        self._seq += 1
        return PerceptionFrame(
            source=self.config.name, seq=self._seq, stamp=stamp, episode_id=self.episode_id, poses=poses
        )

    def _fused(
        self, side: float, sightings: Sequence[tuple[int, Detection]]
    ) -> tuple[np.ndarray | None, bool]:
        """The joint pose of a marker two or more cameras see, and whether it fits them within a pixel."""
        if len(sightings) < 2:
            return None, False
        views = []
        starts = []
        for index, detection in sightings:
            camera = self.cameras[index]
            views.append(
                View(
                    index,
                    camera.world_camera,
                    camera.detector.camera_matrix,
                    camera.detector.distortion,
                    detection.corners,
                )
            )
            starts.extend(camera.world_camera @ pose for pose in detection.candidates)
        fused = fuse(side, views, starts, self.config.fusion_max_error_px)
        if fused is None:
            return None, False
        return fused.world_marker, fused.rms_px <= 1.0

    def read(self) -> list[np.ndarray | None] | None:
        """The next frame of every camera (``cv2.VideoCapture``, reopened at its end: a file or sequence loops).

        Every camera grabs first and decodes after, so the frames are as close in time as the cameras allow.
        None: no camera gave a frame.
        """
        captures = [camera.open(self.config.name) for camera in self.cameras]
        grabbed = [capture.grab() for capture in captures]
        images: list[np.ndarray | None] = []
        for camera, capture, ok in zip(self.cameras, captures, grabbed, strict=True):
            image = None
            if ok:
                ok, image = capture.retrieve()
            if not ok:
                camera.close()
                image = None
            images.append(image)
        return images if any(image is not None for image in images) else None

    def close(self) -> None:
        for camera in self.cameras:
            camera.close()


def camera_rotation_quat(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """A rotation matrix as the (x, y, z, w) quaternion the config's extrinsic takes."""
    q = matrix_to_quat(rotation)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
