"""Re-registration from observed poses, between steps: the twin's belief about the world follows what is seen.

The paper's "sync" is simulator-state progression only: the twin never looks at the world again, and a divergence
halts the episode although nothing is wrong but the twin's belief. Here perception sources (``services.perception``)
publish observed poses; control asks the twin to re-register between steps (never during a filter or a validation:
the twin's one worker thread runs one operation at a time, and control asks only after a step's execution).

A body moves when an observation of it is confident (``resync_min_confidence``), agrees with itself over the latest
``resync_window`` observations (each within ``resync_agreement`` / ``resync_agreement_deg`` of their median), and
disagrees with the twin beyond ``resync_position`` / ``resync_rotation_deg``. A held body is corrected relative to the
gripper: the grasp transform becomes the observed one (it slipped), so every later rigid transfer (paper Eq. 4) uses
where the object really is in the hand. A correction past ``resync_max_correction`` / ``resync_max_correction_deg``
is not applied: the episode halts with the reason (re-registration explains the world, it never hides a fault),
unless the robot touched that body since the last re-registration (the gate's physics or the executor's measured
contacts): then the robot knocked it over, and the twin takes it where it is seen (``tipped``; issue 30 §3).
Any correction bumps the state version and issues a ``resync`` grant: the executor moves its version chain on with
it, so every grant for the old version is void.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from shared.geometry import (
    invert,
    pose_matrix,
    quat_angle,
    quat_from_axis_angle,
    quat_from_yaw,
    quat_multiply,
    quat_to_matrix,
)
from shared.messages import Correction, PerceptionFrame
from shared.settings.twin import TwinConfig

KEEP_FRAMES = 64  # per source: a few seconds at a camera's rate, far more than any window


@dataclass(frozen=True)
class Estimate:
    """A body's pose that a source saw consistently over the window."""

    body: str
    source: str
    position: np.ndarray
    orientation: np.ndarray
    count: int


class ObservationBuffer:
    """The latest frames of every perception source (filled by the service's subscription, read on the twin's thread).

    Appends and reads of a ``deque`` are atomic in CPython; readers take a copy (``list``) before iterating.
    """

    def __init__(self, keep: int = KEEP_FRAMES) -> None:
        self._keep = keep
        self._frames: dict[str, deque[PerceptionFrame]] = {}
        self._heard: dict[str, float] = {}  # source -> monotonic time of its last frame

    def add(self, frame: PerceptionFrame) -> None:
        frames = self._frames.get(frame.source)
        if frames is None:
            frames = self._frames.setdefault(frame.source, deque(maxlen=self._keep))
        frames.append(frame)
        self._heard[frame.source] = time.monotonic()

    def sources(self, within_s: float = 5.0) -> list[str]:
        """Sources heard in the last ``within_s`` seconds (a source that stopped is not waited for)."""
        now = time.monotonic()
        return sorted(s for s, t in self._heard.items() if now - t <= within_s)

    def idle(self, source: str, after: float) -> int:
        """Frames naming no episode captured after ``after``: the source is alive but sees nothing to report
        (a sim source on a real robot or a dry run, whose world it cannot see)."""
        return sum(1 for f in list(self._frames.get(source, ())) if f.stamp > after and not f.episode_id)

    def since(self, after: float, episode_id: str) -> dict[str, list[PerceptionFrame]]:
        """Every source's frames of this episode captured after ``after``, oldest first (a frame naming no episode
        only says its source is alive)."""
        out: dict[str, list[PerceptionFrame]] = {}
        for source, frames in list(self._frames.items()):
            kept = [f for f in list(frames) if f.stamp > after and f.episode_id == episode_id]
            if kept:
                out[source] = sorted(kept, key=lambda f: f.stamp)
        return out


def estimate(frames: list[PerceptionFrame], body: str, config: TwinConfig) -> Estimate | str | None:
    """The body's consistent pose over the window of the latest confident observations.

    None: too few observations (not seen, or hidden); a string: seen, but the observations disagree (why).
    """
    observed = [
        p for f in frames for p in f.poses if p.body == body and p.confidence >= config.resync_min_confidence
    ]
    if len(observed) < config.resync_window:
        return None
    window = observed[-config.resync_window :]
    positions = np.array([p.pose.position for p in window], dtype=np.float64)
    median = np.median(positions, axis=0)
    spread = float(np.linalg.norm(positions - median, axis=1).max())
    if spread > config.resync_agreement:
        return f"{body}: observations {spread * 1000:.0f} mm apart"
    quats = np.array([p.pose.orientation for p in window], dtype=np.float64)
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    # q and -q are one rotation: align every sign with the first before averaging.
    quats *= np.where(quats @ quats[0] < 0, -1.0, 1.0)[:, None]
    mean = quats.mean(axis=0)
    mean /= np.linalg.norm(mean)
    turn = max(math.degrees(quat_angle(q, mean)) for q in quats)
    if turn > config.resync_agreement_deg:
        return f"{body}: observations {turn:.1f} deg apart"
    return Estimate(body, frames[-1].source, median, mean, len(window))


def nearest_equivalent(seen: np.ndarray, belief: np.ndarray, period: float | None) -> np.ndarray:
    """The orientation that looks like ``seen`` and is nearest ``belief``, for a body whose shape repeats every
    ``period`` of yaw about its own z axis (None: round, every yaw). A tape ring turned 50 degrees about its axis is
    the same ring: such a turn is neither a correction nor, past the bound, a fault."""
    if period is None:
        # Only the axis is seen: tilt the belief's axis onto the seen one, keep its yaw.
        have, want = quat_to_matrix(belief)[:, 2], quat_to_matrix(seen)[:, 2]
        axis = np.cross(have, want)
        sine, cosine = float(np.linalg.norm(axis)), float(np.clip(have @ want, -1.0, 1.0))
        if sine < 1e-9:
            return np.asarray(belief, dtype=np.float64) if cosine > 0 else np.asarray(seen, dtype=np.float64)
        return quat_multiply(quat_from_axis_angle(axis / sine, math.atan2(sine, cosine)), belief)
    count = max(1, round(2 * math.pi / period))
    candidates = [quat_multiply(seen, quat_from_yaw(k * period)) for k in range(count)]
    return min(candidates, key=lambda q: quat_angle(q, belief))


@dataclass
class Plan:
    """What a re-registration would do: the corrections, or why it halts instead, and what was left alone."""

    moves: list[tuple[Estimate, Correction]]
    halt: str
    notes: list[str]


def plan_corrections(
    frames: dict[str, list[PerceptionFrame]],
    poses: dict[str, tuple[np.ndarray, np.ndarray]],
    held: str | None,
    config: TwinConfig,
    periods: dict[str, float | None] | None = None,
    always: frozenset[str] = frozenset(),
    touched: frozenset[str] = frozenset(),
    exact: bool = False,
) -> Plan:
    """Compare each body's consistent observation (first source by name that has one) with the twin's pose, up to
    the body's yaw symmetry (``periods``: name -> yaw period, None for round bodies; absent: no symmetry).

    A body in ``always`` (one the gripper just let go of, though the twin believed it held) moves to where it was
    seen however close that is, and not seeing it halts: nothing else tells the twin where it is. A body in
    ``touched`` (the robot touched it since the last re-registration) that is seen past the safety bound was
    knocked over by the robot: it is taken where seen, position and full orientation (``Correction.tipped``), where
    a body nobody touched still halts. A held body is touched by definition: one seen past the bound in the hand (a
    grasp closed on it askew) is corrected relative to the gripper like any slip, however far.
    ``exact``: every consistent observation moves its body, however close to the twin's (the completion check)."""
    moves: list[tuple[Estimate, Correction]] = []
    halts: list[str] = []
    notes: list[str] = []
    for name, (position, orientation) in poses.items():
        found: Estimate | None = None
        for source in sorted(frames):
            result = estimate(frames[source], name, config)
            if isinstance(result, str):
                notes.append(f"{source}: {result}")
            elif result is not None:
                found = result
                break
        if found is None:
            if name in always:
                halts.append(f"{name} is not seen by any perception source: the twin cannot tell where it is")
            continue
        if periods is not None and name in periods:
            turned_to = nearest_equivalent(found.orientation, orientation, periods[name])
            found = Estimate(found.body, found.source, found.position, turned_to, found.count)
        moved = float(np.linalg.norm(found.position - position))
        turned = math.degrees(quat_angle(found.orientation, orientation))
        close = moved <= config.resync_position and turned <= config.resync_rotation_deg
        if close and name not in always and not (exact and (moved > 0 or turned > 0)):
            continue
        past = moved > config.resync_max_correction or turned > config.resync_max_correction_deg
        tipped = past and name in touched
        if past and not tipped:
            halts.append(
                f"{name} seen by {found.source} {moved * 1000:.0f} mm / {turned:.0f} deg from the twin, over the "
                f"safety bound (twin.resync_max_correction = {config.resync_max_correction * 1000:.0f} mm, "
                f"twin.resync_max_correction_deg = {config.resync_max_correction_deg:.0f})"
            )
            continue
        correction = Correction(
            body=name,
            source=found.source,
            position_m=moved,
            rotation_deg=turned,
            held=name == held,
            observations=found.count,
            tipped=tipped,
        )
        moves.append((found, correction))
    halt = ("re-registration refused: " + "; ".join(halts)) if halts else ""
    return Plan(moves=[] if halt else moves, halt=halt, notes=notes)


def held_grasp(tcp: np.ndarray, found: Estimate) -> np.ndarray:
    """The held body's new pose in the TCP frame: where the hand really holds it."""
    return invert(tcp) @ pose_matrix(found.position, found.orientation)
