"""The ``aruco`` perception source: square fiducials on the objects, seen by a calibrated camera (OpenCV's cv2.aruco).

Per frame: ``cv2.aruco.ArucoDetector`` finds the markers (sub-pixel corners), ``cv2.solvePnP`` with
``SOLVEPNP_IPPE_SQUARE`` gives each marker's pose in the camera frame from its known side, and the object's pose in
the world follows from the chain ``world <- Base (the robot's) <- camera (extrinsic) <- marker <- object`` (the
marker's pose on the object is in the task file, ``[[objects]] marker``). A marker smaller than ``min_side_px`` or
with a reprojection error over a pixel is reported with low confidence: the twin ignores it by default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from services.perception.config import Extrinsic, Intrinsics, PerceptionConfig
from shared.errors import ConfigError
from shared.geometry import invert, matrix_pose, matrix_to_quat, pose_matrix, quat_from_yaw
from shared.messages import BodySpec, MarkerSpec, ObservedPose, PerceptionFrame, Pose, SceneSpec
from shared.sim.shapes import half_height

LOW_CONFIDENCE = 0.3
AMBIGUITY = 3.0  # two poses whose reprojection errors are within this factor are told apart by the prior


@dataclass(frozen=True)
class Detection:
    """One marker in one image: its id, its pose in the (OpenCV) camera frame, how large and how well it fits."""

    id: int
    camera_marker: np.ndarray  # 4x4
    side_px: float
    reprojection_px: float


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

    def __init__(self, dictionary_name: str, intrinsics: Intrinsics) -> None:
        parameters = cv2.aruco.DetectorParameters()
        # The corners are refined here (``_refine``): the pose's accuracy is the corners' accuracy.
        parameters.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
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
        corners, ids, _ = self.detector.detectMarkers(grey)
        found: list[Detection] = []
        if ids is None:
            return found
        for quad, marker_id in zip(corners, ids.ravel(), strict=True):
            side = sizes.get(int(marker_id))
            if side is None:
                continue
            quad = self._refine(grey, quad)
            half = side / 2
            # cv2.aruco's corner order: top-left, top-right, bottom-right, bottom-left (marker frame: y up).
            points = np.array(
                [[-half, half, 0.0], [half, half, 0.0], [half, -half, 0.0], [-half, -half, 0.0]]
            )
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
            transform = np.eye(4)
            transform[:3, :3] = cv2.Rodrigues(rvec)[0]
            transform[:3, 3] = tvec.ravel()
            side_px = float(np.linalg.norm(np.roll(image_points, 1, axis=0) - image_points, axis=1).mean())
            found.append(Detection(int(marker_id), transform, side_px, error))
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


class ArucoSource:
    """Observed object poses from camera frames: the markers of the scene's bodies, through the calibration."""

    def __init__(self, config: PerceptionConfig) -> None:
        if config.intrinsics is None or config.extrinsic is None:
            raise ConfigError(
                f"perception source {config.name!r}: an aruco source needs intrinsics and extrinsic"
            )
        self.config = config
        self.detector = ArucoDetector(config.dictionary, config.intrinsics)
        self.world_camera = base_in_world(config) @ camera_in_base(config.extrinsic)
        self.markers: dict[int, tuple[str, float, np.ndarray]] = {}  # id -> (body, side, marker in body)
        self.episode_id = ""
        self._seq = 0
        self._capture: cv2.VideoCapture | None = None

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

    def observe(self, image: np.ndarray, stamp: float) -> PerceptionFrame:
        """The frame's observations: each known marker's body, posed in the world."""
        sizes = {marker_id: side for marker_id, (_, side, _) in self.markers.items()}
        poses = []
        # Markers are printed on top faces (the default): world up, in the camera frame.
        up = self.world_camera[:3, :3].T @ np.array([0.0, 0.0, 1.0]) if self.config.upright else None
        for detection in self.detector.detect(image, sizes, up):
            body, _, marker_body = self.markers[detection.id]
            world_body = self.world_camera @ detection.camera_marker @ invert(marker_body)
            position, orientation = matrix_pose(world_body)
            confident = detection.side_px >= self.config.min_side_px and detection.reprojection_px <= 1.0
            poses.append(
                ObservedPose(
                    body=body,
                    pose=Pose(position=tuple(position), orientation=tuple(orientation)),
                    confidence=1.0 if confident else LOW_CONFIDENCE,
                )
            )
        self._seq += 1
        return PerceptionFrame(
            source=self.config.name, seq=self._seq, stamp=stamp, episode_id=self.episode_id, poses=poses
        )

    def read(self) -> np.ndarray | None:
        """The next frame from ``cv2.VideoCapture`` (reopened at its end: a file or image sequence loops)."""
        capture = self._capture
        if capture is None or not capture.isOpened():
            source = self.config.capture
            capture = cv2.VideoCapture(source if isinstance(source, int) else str(source))
            if not capture.isOpened():
                raise ConfigError(
                    f"perception source {self.config.name!r}: cv2.VideoCapture cannot open {source!r}"
                )
            self._capture = capture
        ok, image = capture.read()
        if not ok:
            capture.release()
            self._capture = None
            return None
        return image

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None


def camera_rotation_quat(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """A rotation matrix as the (x, y, z, w) quaternion the config's extrinsic takes."""
    q = matrix_to_quat(rotation)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
