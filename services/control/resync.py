"""Between steps: ask the twin to re-register from observed poses, and move the executor's version chain with it.

Control asks after the episode began and after every step that moved the robot (the world changed), before the next
step plans: never while a filter or a validation runs. The twin answers what it corrected (recorded on the step that
plans from the corrected state) and a ``resync`` grant; the executor takes the grant and moves its version on, so
every grant for the old version is void. A correction past the twin's safety bound halts the episode.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from shared import keys
from shared.bus import Bus
from shared.messages import ResyncRequest, SyncRequest, TwinState
from shared.settings.project import ProjectConfig


@dataclass
class ResyncOutcome:
    state: TwinState
    record: dict[str, Any] = field(default_factory=dict)
    halt: str = ""


async def resync(
    bus: Bus,
    config: ProjectConfig,
    episode_id: str,
    state: TwinState,
    after: float,
    world_seq: int | None,
    gripper_empty: bool = False,
    touched: list[str] | None = None,
    exact: bool = False,
) -> ResyncOutcome:
    """``after``: when the world came to rest (no frame captured before counts); ``world_seq``: the simulated world's
    state the executor reached (its last reply's), what a sim source's frames show; ``gripper_empty``: the grasp
    missed, the twin lets go of the body it believed held and places it where seen; ``touched``: the bodies the
    executor measured the robot touching since the last re-registration (one seen past the bound was tipped)."""
    twin = config.twin
    started = time.perf_counter()
    request = ResyncRequest(
        episode_id=episode_id,
        version=state.version,
        after=after,
        world_seq=world_seq,
        gripper_empty=gripper_empty,
        touched=touched or [],
        exact=exact,
    )
    reply = await bus.request(
        keys.TWIN_RESYNC.key(config.cell, twin.instance),
        keys.TWIN_RESYNC,
        request,
        timeout=config.control.twin_timeout_s + twin.resync_wait_s + 1.0,
    )
    record: dict[str, Any] = {
        "corrections": [c.model_dump() for c in reply.corrections],
        # Containers whose liquid the twin set to what a source weighed (services/twin/liquid.py).
        "liquid": [c.model_dump() for c in reply.liquid],
        "frames": reply.frames,
        "waited_ms": round(reply.waited_ms, 1),  # the twin's wait for frames
        "twin_ms": round(reply.elapsed_ms, 1),  # the twin's whole time (the wait, the corrections)
        "detail": reply.detail,
        "from_version": state.version,
        "to_version": reply.state.version,
    }
    if reply.halt:
        record["halt"] = reply.halt
        record["round_trip_ms"] = round((time.perf_counter() - started) * 1000, 1)
        return ResyncOutcome(state, record, reply.halt)
    if reply.grant is not None:
        synced = await bus.request(
            keys.EXEC_SYNC.key(config.cell, config.executor.instance),
            keys.EXEC_SYNC,
            SyncRequest(grant=reply.grant, state=reply.state),
            timeout=config.control.executor_timeout_s,
        )
        record["executor_version"] = synced.version
    # Control's whole time on it (the executor's sync included): less twin_ms, the Zenoh hops.
    record["round_trip_ms"] = round((time.perf_counter() - started) * 1000, 1)
    return ResyncOutcome(reply.state, record)
