"""The perception sources' own parts: the aruco source recovers a known pose from a rendered camera frame read
through ``cv2.VideoCapture``, and from the frames of several far cameras at once (fused) where one alone cannot; the
sim source does not see what its camera cannot see; bad config names the field."""

from __future__ import annotations

import math
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.cli.bench.aruco import MarkedWorld, camera_config, source_for, with_markers
from services.executor.backends import SimWorldBackend
from services.perception.aruco import ArucoSource
from services.perception.simsource import SimSource
from shared import tasks
from shared.cameras import Camera, ViewSpec
from shared.config import PROJECT_ROOT
from shared.errors import ConfigError
from shared.geometry import matrix_to_quat, pose_matrix, quat_angle, quat_from_yaw
from shared.messages import WorldState
from shared.settings.executor import SimWorldConfig
from shared.settings.perception import PerceptionConfig
from shared.settings.project import load_project_config

from .conftest import twin_after

BASE = pose_matrix((0.0, -0.34, 0.7), quat_from_yaw(-math.pi / 2))
INTRINSICS = "{fx=600, fy=600, cx=320, cy=240}"
EXTRINSIC = "{position=[0, 0, 1], orientation=[0, 0, 0, 1]}"


def test_the_aruco_source_recovers_a_known_pose_from_a_rendered_image(tmp_path: Path):
    scene = with_markers(tasks.load_task("sponge_stacking").reset(3))
    marked = MarkedWorld(scene, tmp_path)
    try:
        truth = marked.body_pose("blue_sponge")
        eye = truth[:3, 3] + np.array([0.15, 0.35, 0.45])  # a camera 0.6 m away, looking down at 50 degrees
        camera = Camera(
            ViewSpec(id=1, name="lab", eye=tuple(eye), target=tuple(truth[:3, 3]), fov_deg=45), 640, 480
        )
        image, _ = marked.render(camera, supersample=3)
        cv2.imwrite(str(tmp_path / "frame_000.png"), image)
        source = source_for([camera], BASE)
        capture = str(tmp_path / "frame_%03d.png")
        source = ArucoSource(
            source.config.model_copy(
                update={"cameras": [camera_config(camera, BASE, capture, supersample=3)]}
            )
        )
        source.set_scene(scene, "ep")
        frames = source.read()  # the file, as a camera: cv2.VideoCapture on an image sequence
        assert frames is not None and frames[0] is not None and frames[0].shape == (480, 640, 3)
        observed = {p.body: p for p in source.observe(frames, time.time()).poses}
        assert "blue_sponge" in observed
        seen = observed["blue_sponge"]
        assert seen.confidence >= 0.9
        error_mm = float(np.linalg.norm(np.array(seen.pose.position) - truth[:3, 3])) * 1000
        error_deg = math.degrees(quat_angle(seen.pose.orientation, matrix_to_quat(truth[:3, :3])))
        assert error_mm < 5.0 and error_deg < 2.0, (error_mm, error_deg)
        source.close()
    finally:
        marked.close()


def _errors(pose, truth: np.ndarray) -> tuple[float, float]:
    error_mm = float(np.linalg.norm(np.array(pose.position) - truth[:3, 3])) * 1000
    return error_mm, math.degrees(quat_angle(pose.orientation, matrix_to_quat(truth[:3, :3])))


def test_the_aruco_source_fuses_far_cameras_into_a_pose_within_the_target(tmp_path: Path):
    # Three cameras 1.5-1.9 m from a 4.5 cm marker on a sponge (an 18-22 px square): one camera alone puts it
    # centimetres off in depth; all three together pin it within 5 mm and 2 degrees.
    scene = with_markers(tasks.load_task("sponge_stacking").reset(5))
    marked = MarkedWorld(scene, tmp_path)
    try:
        truth = marked.body_pose("blue_sponge")
        target = tuple(truth[:3, 3])
        eyes = [(-0.95, 0.95, 1.5), (0.95, 0.95, 1.5), (0.9, -0.75, 1.9)]
        cameras = [
            Camera(ViewSpec(id=i + 1, name=f"cam{i}", eye=eye, target=target, fov_deg=32), 640, 480)
            for i, eye in enumerate(eyes)
        ]
        configs = []
        for i, camera in enumerate(cameras):
            image, _ = marked.render(camera, supersample=3)
            cv2.imwrite(str(tmp_path / f"cam{i}_000.png"), image)
            configs.append(camera_config(camera, BASE, str(tmp_path / f"cam{i}_%03d.png"), supersample=3))
        config = source_for(cameras, BASE).config.model_copy(update={"cameras": configs})
        source = ArucoSource(config)
        source.set_scene(scene, "ep")
        frames = source.read()
        assert frames is not None and all(f is not None for f in frames)
        fused = {p.body: p for p in source.observe(frames, time.time()).poses}["blue_sponge"]
        error_mm, error_deg = _errors(fused.pose, truth)
        assert fused.confidence == 1.0
        assert error_mm < 5.0 and error_deg < 2.0, (error_mm, error_deg)
        # Each camera alone: the single-view estimate, at the lower confidence of a marker only one camera sees.
        alone = []
        for i, image in enumerate(frames):
            only = [image if j == i else None for j in range(len(frames))]
            seen = {p.body: p for p in source.observe(only, time.time()).poses}["blue_sponge"]
            assert seen.confidence <= config.single_view_confidence
            alone.append(_errors(seen.pose, truth)[0])
        assert max(alone) > 5.0 > 2 * error_mm, (alone, error_mm)  # a lone camera misses the target here
        source.close()
    finally:
        marked.close()


def test_the_sim_source_sees_only_what_its_camera_can_see():
    scene = tasks.load_task("sponge_stacking").reset(0)
    backend = SimWorldBackend(SimWorldConfig())
    try:
        start = backend.begin(scene)
        truth = WorldState(
            episode_id="ep",
            seq=1,
            stamp=time.time(),
            scene=backend.scene,
            joints=[float(q) for q in start.joints],
            tcp=start.tcp,
            bodies=start.bodies,
        )
        seen = SimSource(PerceptionConfig(name="sim", source="sim", dropout=0.0))
        seen.update(truth)
        assert {p.body for p in seen.capture(time.time()).poses} == {"yellow_sponge", "blue_sponge"}
        # A camera under the table sees neither sponge; a moving world is not looked at.
        under = SimSource(
            PerceptionConfig(name="sim", source="sim", dropout=0.0, camera_position=(0.0, 0.0, 0.2))
        )
        under.update(truth)
        frame = under.capture(time.time())
        assert frame.poses == [] and under.hidden == ["blue_sponge", "yellow_sponge"]
        seen.update(truth.model_copy(update={"seq": 2, "moving": True}))
        assert seen.capture(time.time()).episode_id == ""  # alive, but nothing to re-register from
        seen.close()
        under.close()
    finally:
        backend.close()


@pytest.mark.parametrize(
    ("override", "field"),
    [
        pytest.param(
            'perception=[{name="cam", source="aruco"}]', "capture, intrinsics, extrinsic", id="aruco"
        ),
        pytest.param('perception=[{name="sim", source="sim", rate_hz=0}]', "rate_hz", id="rate"),
        pytest.param("twin.resync_window=0", "resync_window", id="window"),
        pytest.param(
            f'perception=[{{name="cam", source="aruco", cameras=[{{name="a", capture=0, intrinsics={{fx=0, fy=600, '
            f"cx=320, cy=240}}, extrinsic={EXTRINSIC}}}]}}]",
            r"cameras\.0\.intrinsics\.fx",
            id="camera-intrinsics",
        ),
        pytest.param(
            f'perception=[{{name="cam", source="aruco", cameras=[{{name="a", capture=0, intrinsics={INTRINSICS}, '
            f"extrinsic={{position=[0, 0, 1], orientation=[0, 0, 0, 2]}}}}]}}]",
            r"cameras\.0\.extrinsic.*orientation",
            id="camera-extrinsic",
        ),
        pytest.param(
            f'perception=[{{name="cam", source="aruco", cameras=[{{name="a", intrinsics={INTRINSICS}, '
            f"extrinsic={EXTRINSIC}}}]}}]",
            r"cameras\.0\.capture",
            id="camera-capture",
        ),
        pytest.param(
            f'perception=[{{name="cam", source="aruco", capture=0, cameras=[{{name="a", capture=0, '
            f"intrinsics={INTRINSICS}, extrinsic={EXTRINSIC}}}]}}]",
            "give either cameras or capture",
            id="cameras-and-capture",
        ),
        pytest.param(
            f'perception=[{{name="cam", source="aruco", cameras=[{{name="a", capture=0, intrinsics={INTRINSICS}, '
            f'extrinsic={EXTRINSIC}}}, {{name="a", capture=1, intrinsics={INTRINSICS}, extrinsic={EXTRINSIC}}}]}}]',
            r"camera names must be unique, repeated: \['a'\]",
            id="camera-names",
        ),
    ],
)
def test_bad_perception_config_names_the_field(override, field):
    with pytest.raises(ConfigError, match=field):
        load_project_config(PROJECT_ROOT / "configs" / "default.toml", [override])


def test_the_sim_camera_sees_the_middle_roll_of_a_stack_by_its_side():
    """The reference solution stacks the red tape on the green one and the blue on the red: the red roll's top is
    under the blue one, its side in plain view. The camera sees all three (before the side points it missed the
    red one, and the completion check judged the blue roll against a red one never re-registered)."""
    twin = twin_after("tape_stacking", 0, 4)
    try:
        state = twin.snapshot()
        assert twin.scene is not None
        truth = WorldState(
            episode_id="ep",
            seq=1,
            stamp=time.time(),
            scene=twin.scene,
            joints=list(state.joints),
            tcp=state.tcp,
            bodies=state.bodies,
        )
    finally:
        twin.close()
    positions = {b.name: np.array(b.position) for b in truth.bodies}
    assert positions["blue_tape"][2] > positions["red_tape"][2] > positions["green_tape"][2]  # stacked
    source = SimSource(PerceptionConfig(name="sim", source="sim", dropout=0.0))
    try:
        assert {"green_tape", "red_tape", "blue_tape"} <= source.visible(truth)
    finally:
        source.close()
