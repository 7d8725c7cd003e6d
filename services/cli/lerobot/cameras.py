"""The export's cameras: the twin's scene at each frame drawn by the render farm's own mirror (in this process).

A frame's state is not a committed twin version (it lies between two), so the farm, which draws committed versions
only, cannot be asked for it; the export draws it with the same ``SceneMirror`` and the same drawing call a
``policy:<name>`` episode's observation gets from the farm (no candidates, no Set-of-Mark labels: what a policy
trained on the dataset is shown when it runs in this harness), so training and inference images match.

- ``base``: a view of the views file (``--base-view``, default 1, the canonical front view, framed on the
  episode's workspace);
- ``wrist``: the flange camera of ``[render.wrist]`` (``shared.cameras.WristCamera``) where the arm is at the frame,
  without the TCP marker (the farm's view 0 is drawn the same way).

On the real robot the frames are the twin's, rendered the same way: the cameras of the cell are not recorded yet.
"""

from __future__ import annotations

import numpy as np

from services.cli.lerobot.frames import EpisodeFrames, scene_state
from services.render.renderer import SceneMirror
from shared.cameras import ViewSpec, load_views
from shared.config import resolve_path
from shared.errors import ConfigError
from shared.messages import SceneSpec
from shared.settings.project import ProjectConfig
from shared.sim import cell
from shared.sim.ur5e import UR5eKinematics

CAMERAS = ("base", "wrist")


def base_view(config: ProjectConfig, view: int) -> ViewSpec:
    views = load_views(resolve_path(config.render.views_file))
    if view not in views:
        raise ConfigError(
            f"--base-view: no view {view} in {config.render.views_file} (views: {sorted(views)})"
        )
    return views[view]


def render_episode(
    episode: EpisodeFrames, config: ProjectConfig, base: ViewSpec, width: int, height: int
) -> dict[str, list[np.ndarray]]:
    """Every frame of ``episode`` from both cameras: (height, width, 3) uint8 RGB each."""
    if episode.record.scene is None:
        raise ConfigError(
            f"episode {episode.record.id} has no scene in the store: its frames cannot be drawn"
        )
    kin = UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
    mirror = SceneMirror("tiny")  # deterministic bytes: the same export twice gives the same videos
    images: dict[str, list[np.ndarray]] = {name: [] for name in CAMERAS}
    try:
        mirror.load(SceneSpec.model_validate(episode.record.scene))
        for frame in episode.frames:
            mirror.apply(scene_state(frame, kin))
            images["base"].append(mirror.draw(base, width, height, [], False, []).image)
            wrist = mirror.wrist(config.render.wrist)
            images["wrist"].append(mirror.draw(wrist, width, height, [], False, [], tcp_ring=False).image)
    finally:
        mirror.close()
    return images
