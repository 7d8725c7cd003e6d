"""Decisions never depend on timing: one seeded episode, run serially without renders and then planned ahead with
renders, under an extra CPU load started here, makes the same decision at every step (``records.decisions``: the state planned from, every proposal
and its filter outcome, the choice and its score, the views, validation, execution, re-registration).

The services are real (twin, executor on the simulated world, fusion, the oracle evaluator, the sim perception
source) on real Zenoh sessions; the episode loop is control's own ``EpisodeRunner``. The setting is chosen to exercise
every path that used to leak timing into decisions:

- re-registration after every motion: the twin's thresholds are below the sim source's error (1 mm), so every
  re-registration corrects bodies, and with a body missed in 30 % of frames what it corrects depends on which
  frames it used (with the periodic frames it waited for, this test failed); and since a correction changes the
  state a step was planned ahead on, every planned-ahead step is discarded and planned again;
- a discarded step's draws from the episode's RNG, the orientation relation it learned and the number it asked the
  evaluators under: the oracle's perception noise is on (0.5, half of it drawn fresh at every question), and
  its fresh draws are keyed by that number;
- the world states' numbering: both episodes run on the same executor, whose world-state counter (what the sim
  source seeds its errors by) now starts again with every episode.
"""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

import pytest

from services.control.records import decisions
from services.control.store import EpisodeStore
from services.evaluator.service import EvaluatorService
from services.executor.service import ExecutorService
from services.fusion.service import FusionService
from services.perception.service import PerceptionService
from services.render.service import RenderService
from services.twin.service import TwinService
from tests.conftest import episode_in_process, make_config

SETTING = (
    'evaluators=[{name = "oracle", provider = "oracle", seed = 0, noise = 0.5, fresh = 0.5}]',
    "twin.resync_position=0.0005",
    "twin.resync_rotation_deg=0.2",
    "planner.max_steps=5",
    # A body missed in many frames: which frames re-registration used would show in what it corrected.
    'perception=[{name = "sim", source = "sim", dropout = 0.3}]',
)
BUSY = "while True:\n    pass\n"


@pytest.mark.slow
async def test_a_seeded_episode_decides_the_same_serially_and_planned_ahead_with_renders_under_load(
    start_service, client_bus, tmp_path: Path, endpoint: str
):
    """Slow: two whole episodes through seven services, the second planned ahead over real time while two busy
    processes load the machine on purpose (about 15 s; in the fast tier the load slowed every test beside it)."""
    # Serially through a fusion that renders nothing (as the oracle studies run), planned ahead through one that
    # renders the eight views on a render worker and sends them to the evaluator: the oracle reads no pixels, so
    # renders may cost time only.
    serial_config = make_config(
        tmp_path, endpoint, *SETTING, "control.plan_ahead=false", "fusion.render=false"
    )
    ahead_config = make_config(
        tmp_path,
        endpoint,
        *SETTING,
        "control.plan_ahead=true",
        'fusion.instance="rendering"',
        "render.width=160",  # the size does not matter here, only that the views are rendered
        "render.height=120",
    )
    await start_service(TwinService, "main", serial_config)
    await start_service(ExecutorService, "main", serial_config)
    await start_service(PerceptionService, "sim", serial_config)
    await start_service(EvaluatorService, "oracle", serial_config)
    await start_service(FusionService, "main", serial_config)
    await start_service(RenderService, "w0", ahead_config)
    await start_service(FusionService, "rendering", ahead_config)
    with EpisodeStore(tmp_path / "episodes.sqlite") as store:
        serial = await episode_in_process(client_bus, serial_config, store, seed=3)
        # Two busy processes on this machine's cores while the planned-ahead run goes: every service of the test
        # runs later than it did serially, and the periodic perception frames come at other moments.
        load = [await asyncio.create_subprocess_exec(sys.executable, "-c", BUSY) for _ in range(2)]
        try:
            ahead = await episode_in_process(client_bus, ahead_config, store, seed=3)
        finally:
            for process in load:
                process.kill()
                await process.wait()
    counted = decisions(serial.steps)
    assert len(counted) == 5, [s.outcome for s in serial.steps]
    moved_after = [s for s in serial.steps[1:] if s.resync.get("corrections")]
    assert moved_after, "re-registration corrected nothing after a motion: the setting tests nothing"
    assert all(not s.images for s in serial.steps) and any(s.images for s in ahead.steps)
    discarded = [s for s in ahead.steps if s.outcome.startswith("discarded")]
    assert discarded and all("re-registration corrected" in s.outcome for s in discarded), [
        s.outcome for s in ahead.steps
    ]
    assert decisions(ahead.steps) == counted
    assert (serial.status, serial.reason) == (ahead.status, ahead.reason)
