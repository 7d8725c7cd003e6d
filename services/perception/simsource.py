"""The ``sim`` perception source: the simulated world's true poses as a camera would report them.

The executor's ``sim`` backend publishes its world's truth (``ag/<cell>/executor/<instance>/world``); this source
looks at it through a modelled camera: only bodies whose centre the camera can see (a ray from the eye, in a
collision copy of the world's own scene) are observed, each frame misses a visible body with probability
``dropout``, positions get Gaussian noise per axis and orientations a random rotation of Gaussian angle (drawn once
per world state and body, seeded: a still camera looking at a still world makes the same error in every frame),
and the frame is published ``latency_s`` after its capture. With ``weigh_liquid``, every container stands on a scale:
each frame also reports the share of the scene's liquid each container holds (``LiquidReading``), with a Gaussian
error of ``liquid_noise`` drawn once per world state and container, and no dropout (a scale does not look); a
container the robot holds is off its scale and not weighed. While the world moves (a segment running) nothing is captured:
the twin re-registers from a world at rest only. So the twin never gets the world's truth for free.

Re-registration does not wait for the periodic captures: it asks (``frames``) for the frames the camera's next
captures of the world state the executor just reached would be. A still camera looking at a still world makes the
same error in each of them; only the dropout differs, drawn from the state and the frame's index, so the same
world state gives the same frames however late, and however many times, they are asked for.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

from shared import tasks
from shared.geometry import quat_from_axis_angle, quat_multiply, quat_to_matrix
from shared.messages import BodySpec, LiquidReading, ObservedPose, PerceptionFrame, Pose, WorldState
from shared.settings.perception import PerceptionConfig
from shared.sim.bullet import pb
from shared.sim.shapes import envelope_shape, half_height
from shared.sim.world import World
from shared.tasks import liquid


def sample_points(spec: BodySpec, position: np.ndarray, orientation: np.ndarray) -> list[np.ndarray]:
    """World points a camera looks at to see a body: its centre, five points just under its top face, and four
    inside its sides at mid-height. A body in the middle of a stack (a tape roll with another on it) shows its side,
    not its top: without the side points the camera never saw it, and re-registration left it where the twin
    believed it (a false completion in the seed-0 study, tape_stacking 9)."""
    shape = envelope_shape(spec)
    top = 0.9 * half_height(spec)
    if shape in ("box", "mesh"):
        hx, hy = 0.75 * spec.size[0] / 2, 0.75 * spec.size[1] / 2
    else:
        hx = hy = 0.75 * spec.size[0] * (0.7 if shape == "sphere" else 1.0)
    local = [
        (0, 0, 0),
        (0, 0, top),
        (hx, 0, top),
        (-hx, 0, top),
        (0, hy, top),
        (0, -hy, top),
        (hx, 0, 0),
        (-hx, 0, 0),
        (0, hy, 0),
        (0, -hy, 0),
    ]
    rotation = quat_to_matrix(orientation)
    return [position + rotation @ np.array(p, dtype=np.float64) for p in local]


class SimSource:
    """Turns the world's latest published truth into noisy, partial observations (one PyBullet client, one thread)."""

    def __init__(self, config: PerceptionConfig) -> None:
        self.config = config
        self.truth: WorldState | None = None
        self._world: World | None = None
        self._scene_key = ""
        self._rng = np.random.default_rng(config.seed)
        self._seq = 0
        self.hidden: list[str] = []  # bodies the camera could not see in the last capture
        # What the camera sees of one published world state (which bodies, then each one's seeded pose): a state
        # never changes once published, so the ray tests run once per state, not at every capture.
        self._seen: tuple[str, int, list[tuple[str, ObservedPose]]] | None = None
        self._weighed: tuple[str, int, list[LiquidReading]] | None = None  # the scales' readings of one state

    def update(self, truth: WorldState) -> None:
        """Take a new publication of the world (newer than the last one of the same episode)."""
        current = self.truth
        if current is not None and current.episode_id == truth.episode_id and truth.seq <= current.seq:
            return
        if current is None or current.episode_id != truth.episode_id:
            digest = hashlib.sha256(f"{self.config.seed}|{truth.episode_id}".encode()).digest()
            self._rng = np.random.default_rng(int.from_bytes(digest[:8], "little"))
        self.truth = truth

    def close(self) -> None:
        if self._world is not None:
            self._world.close()
            self._world = None

    def _geometry(self, truth: WorldState) -> World:
        """A copy of the world's scene posed as the truth says, for the camera's line of sight."""
        key = f"{truth.episode_id}|{truth.scene.task}|{truth.scene.seed}"
        if self._world is None or key != self._scene_key:
            self.close()
            self._world = World(truth.scene)
            self._scene_key = key
        world = self._world
        if truth.joints:
            world.set_joints(np.asarray(truth.joints, dtype=np.float64))
        for body in truth.bodies:
            if body.name not in world.ids:
                continue
            if world.links[body.name] >= 0:
                if body.joint is not None:
                    world.set_joint(body.name, body.joint)
            else:
                world.set_pose(body.name, np.array(body.position), np.array(body.orientation))
        return world

    def visible(self, truth: WorldState) -> set[str]:
        """Bodies the camera sees: a ray from the eye to one of a few points just under the body's top (its centre
        and four around it) hits the body before anything else. A ring's centre is its hole: the points around it
        lie on the ring."""
        world = self._geometry(truth)
        names, targets = [], []
        for body in truth.bodies:
            if body.name not in world.ids:
                continue
            for point in sample_points(
                world.specs[body.name], np.array(body.position), np.array(body.orientation)
            ):
                names.append(body.name)
                targets.append([float(v) for v in point])
        if not names:
            return set()
        eye = [float(v) for v in self.config.camera_position]
        hits = pb.rayTestBatch([eye] * len(targets), targets, physicsClientId=world.client)
        seen = set()
        for name, hit in zip(names, hits, strict=True):
            body_id, link = hit[0], hit[1]
            if body_id == world.ids[name] and (world.links[name] < 0 or link == world.links[name]):
                seen.add(name)
        return seen

    def _error_rng(self, truth: WorldState, body: str) -> np.random.Generator:
        # The episode's task and reset seed, not its id: the same seeded episode sees the same errors in every run.
        scene = truth.scene
        digest = hashlib.sha256(
            f"{self.config.seed}|{scene.task}|{scene.seed}|{truth.seq}|{body}".encode()
        ).digest()
        return np.random.default_rng(int.from_bytes(digest[:8], "little"))

    def _observations(self, truth: WorldState) -> list[tuple[str, ObservedPose]]:
        """Every body the camera sees in this world state, with its observed pose (before any dropout)."""
        cached = self._seen
        if cached is not None and cached[0] == truth.episode_id and cached[1] == truth.seq:
            return cached[2]
        seen = self.visible(truth)
        self.hidden = sorted(b.name for b in truth.bodies if b.name not in seen)
        config = self.config
        observed = []
        for body in truth.bodies:
            if body.name not in seen:
                continue
            # The error is drawn once per world state and body: frames of a still world from a still camera agree
            # (its error is calibration and lighting, not flicker), so a seeded episode re-registers the same way
            # however many frames arrive before the twin asks, and a seeded benchmark repeats itself.
            error = self._error_rng(truth, body.name)
            position = np.array(body.position) + error.normal(0.0, config.position_noise, 3)
            axis = error.normal(size=3)
            angle = math.radians(float(error.normal(0.0, config.rotation_noise_deg)))
            turn = quat_from_axis_angle(axis / (np.linalg.norm(axis) or 1.0), angle)
            orientation = quat_multiply(turn, np.array(body.orientation))
            pose = Pose(position=tuple(position), orientation=tuple(orientation))
            observed.append(
                (body.name, ObservedPose(body=body.name, pose=pose, confidence=config.confidence))
            )
        self._seen = (truth.episode_id, truth.seq, observed)
        return observed

    def weigh(self, truth: WorldState) -> list[LiquidReading]:
        """Every container's share of the scene's liquid as its scale reads it in this world state (none without a
        liquid, or with ``weigh_liquid`` off): the truth plus an error drawn once per state and container."""
        cached = self._weighed
        if cached is not None and cached[0] == truth.episode_id and cached[1] == truth.seq:
            return cached[2]
        readings = []
        if self.config.weigh_liquid and truth.particles:
            task = tasks.load_task(truth.scene.task)
            poses = {b.name: (np.array(b.position), np.array(b.orientation)) for b in truth.bodies}
            for name, share in liquid.shares(task, truth.scene, poses, np.array(truth.particles)).items():
                if name == truth.attached:
                    continue  # lifted off its scale: a scale cannot weigh what the robot holds
                error = self._error_rng(truth, f"liquid in {name}").normal(0.0, self.config.liquid_noise)
                readings.append(
                    LiquidReading(
                        container=name,
                        share=float(np.clip(share + error, 0.0, 1.0)),
                        confidence=self.config.confidence,
                    )
                )
        self._weighed = (truth.episode_id, truth.seq, readings)
        return readings

    def _frame(self, truth: WorldState, stamp: float, dropout: np.random.Generator) -> PerceptionFrame:
        self._seq += 1
        poses = [pose for _, pose in self._observations(truth) if not dropout.random() < self.config.dropout]
        return PerceptionFrame(
            source=self.config.name,
            seq=self._seq,
            stamp=stamp,
            episode_id=truth.episode_id,
            poses=poses,
            liquid=self.weigh(truth),
        )

    def capture(self, stamp: float) -> PerceptionFrame:
        """One periodic frame at ``stamp``. With no world at rest to look at (none yet, or a segment running) it is
        empty and names no episode: it tells the twin the source is alive, and never counts toward a
        re-registration."""
        truth = self.truth
        if truth is None or truth.moving:
            self._seq += 1
            return PerceptionFrame(source=self.config.name, seq=self._seq, stamp=stamp)
        return self._frame(truth, stamp, self._rng)

    def frames(self, truth: WorldState, count: int, stamp: float) -> list[PerceptionFrame]:
        """The ``count`` frames the camera's next captures of ``truth`` (a world at rest) would be, at once: frame k
        misses a visible body with probability ``dropout``, drawn from the world state and k alone, so what
        re-registration sees depends on the state it looks at, never on when it asked."""
        scene = truth.scene
        frames = []
        for index in range(count):
            digest = hashlib.sha256(
                f"{self.config.seed}|{scene.task}|{scene.seed}|{truth.seq}|frame {index}".encode()
            ).digest()
            frames.append(
                self._frame(truth, stamp, np.random.default_rng(int.from_bytes(digest[:8], "little")))
            )
        return frames
