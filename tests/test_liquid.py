"""The liquid is weighed, and the twin's water follows the scales (issue 30): a pour the twin's own simulation
believes done, while the world's bowl holds less, is not judged complete.

The ``sim`` perception source puts a scale under every container of the executor's simulated world
(``PerceptionFrame.liquid``); re-registration sets each container's liquid to the measured share by moving the
twin's particles (``services/twin/liquid.py``), and the completion check's exact re-registration corrects any whole
particle. With real services on Zenoh, the test publishing the world's truth on ``ag/<cell>/executor/main/world`` is
the executor's seam, as in ``tests/test_resync.py``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from services.evaluator.completion import judge_completion
from services.perception.service import PerceptionService
from services.perception.simsource import SimSource
from services.twin.service import TwinService
from services.twin.twin import DigitalTwin
from shared import keys, tasks
from shared.messages import LiquidReading, PerceptionFrame, ResetRequest, ResyncRequest, WorldState
from shared.settings.perception import PerceptionConfig
from shared.settings.twin import TwinConfig
from shared.sim.world import World
from shared.tasks import liquid
from tests.conftest import SECRET, eventually, make_config

TASK = "water_pouring"
TIMEOUT = 30.0


def _poured(world: World, task: tasks.TaskSpec, scene, into_bowl: int) -> np.ndarray:
    """The world's particles with ``into_bowl`` of them moved from the cup onto the bowl's cavity lattice."""
    particles = world.particle_positions()
    poses = {n: world.pose(n) for n in world.movable()}
    free = liquid.free_lattice(task, scene, poses, "steel_bowl", particles, scene.particles.radius)
    particles[:into_bowl] = free[:into_bowl]
    return particles


def _truth(world: World, scene, seq: int, episode: str = "ep") -> WorldState:
    position, orientation = world.tcp()
    return WorldState(
        episode_id=episode,
        seq=seq,
        stamp=time.time(),
        scene=scene,
        joints=[float(q) for q in world.joint_positions()],
        tcp={"position": tuple(position), "orientation": tuple(orientation)},
        bodies=world.body_states(),
        particles=[tuple(float(v) for v in p) for p in world.particle_positions()],
    )


def _weighed(readings: dict[str, float], count: int = 3, confidence: float = 0.9) -> dict:
    now = time.time()
    liquid_readings = [
        LiquidReading(container=c, share=s, confidence=confidence) for c, s in readings.items()
    ]
    return {
        "sim": [
            PerceptionFrame(
                source="sim", seq=k, stamp=now + 0.01 * k, episode_id="ep", liquid=liquid_readings
            )
            for k in range(count)
        ]
    }


def test_the_scales_read_each_containers_share_the_same_for_the_same_state():
    task = tasks.load_task(TASK)
    scene = task.reset(0)
    world = World(scene)
    try:
        world.set_particle_positions(_poured(world, task, scene, 30))
        truth = _truth(world, scene, 1)
        exact = SimSource(PerceptionConfig(name="sim", source="sim", liquid_noise=0.0, dropout=0.0))
        exact.update(truth)
        frame = exact.capture(time.time())
        assert {r.container: r.share for r in frame.liquid} == {"green_cup": 0.75, "steel_bowl": 0.25}
        noisy = SimSource(PerceptionConfig(name="sim", source="sim", dropout=1.0))  # sees no body at all
        noisy.update(truth)
        first, again = noisy.frames(truth, 2, time.time())
        assert first.poses == [] and first.liquid == again.liquid  # a scale does not look: no dropout
        assert {r.container for r in first.liquid} == {"green_cup", "steel_bowl"}
        for reading in first.liquid:
            assert abs(reading.share - {"green_cup": 0.75, "steel_bowl": 0.25}[reading.container]) < 0.02
        lifted = SimSource(PerceptionConfig(name="sim", source="sim", liquid_noise=0.0))
        lifted.update(truth.model_copy(update={"attached": "green_cup"}))
        # The cup the robot holds is off its scale: only the bowl is weighed.
        assert [(r.container, r.share) for r in lifted.capture(time.time()).liquid] == [("steel_bowl", 0.25)]
        lifted.close()
        blind = SimSource(PerceptionConfig(name="sim", source="sim", weigh_liquid=False))
        blind.update(truth)
        assert blind.capture(time.time()).liquid == []  # the liquid is not perceived (before issue 30)
        dry = SimSource(PerceptionConfig(name="sim", source="sim"))
        dry.update(truth.model_copy(update={"particles": []}))
        assert dry.capture(time.time()).liquid == []  # a scene without a liquid weighs none
        for source in (exact, noisy, blind, dry):
            source.close()
    finally:
        world.close()


def _bowl_share(twin: DigitalTwin) -> float:
    assert twin.task is not None and twin.scene is not None
    state = twin.snapshot()
    poses = {b.name: (np.array(b.position), np.array(b.orientation)) for b in state.bodies}
    return liquid.shares(twin.task, twin.scene, poses, np.array(state.particles))["steel_bowl"]


def test_the_twins_water_follows_the_scales_and_a_short_pour_is_not_complete():
    twin = DigitalTwin(TwinConfig(), "c0", SECRET.encode())
    try:
        twin.reset("ep", TASK, 0)
        assert twin.task is not None and twin.scene is not None
        count = len(twin.world.particle_ids)
        request = ResyncRequest(episode_id="ep", version=twin.version, after=0.0)
        # The scales say 85 % reached the bowl and 10 % is still in the cup: the twin pours its own particles so.
        reply = twin.resync(request, _weighed({"steel_bowl": 0.85, "green_cup": 0.10}))
        assert not reply.halt and reply.grant is not None and twin.version == request.version + 1
        corrected = {c.container: c for c in reply.liquid}
        assert corrected["steel_bowl"].believed == 0.0 and corrected["steel_bowl"].observed == 0.85
        assert corrected["steel_bowl"].moved == round(0.85 * count) and corrected["green_cup"].moved < 0
        assert abs(_bowl_share(twin) - 0.85) <= 1.0 / count
        assert judge_completion(twin.task, twin.scene, twin.snapshot()).complete
        # The twin believes 85 %; the world's bowl weighs 79 %: it gives up its topmost particles, onto the table
        # beside it, and the pour is no longer complete (80 % needed).
        request = request.model_copy(update={"version": twin.version})
        short = twin.resync(request, _weighed({"steel_bowl": 0.79, "green_cup": 0.10}))
        (bowl,) = [c for c in short.liquid if c.container == "steel_bowl"]
        assert bowl.moved == round(0.79 * count) - round(0.85 * count) < 0
        assert abs(_bowl_share(twin) - 0.79) <= 1.0 / count
        verdict = judge_completion(twin.task, twin.scene, twin.snapshot())
        assert not verdict.complete, verdict
        # Within resync_liquid_share (0.02) nothing moves; the completion check corrects any whole particle.
        request = request.model_copy(update={"version": twin.version})
        close = twin.resync(request, _weighed({"steel_bowl": 0.80, "green_cup": 0.10}))
        assert not close.liquid and close.grant is None and twin.version == request.version
        exact = twin.resync(
            request.model_copy(update={"exact": True}), _weighed({"steel_bowl": 0.80, "green_cup": 0.10})
        )
        assert [c.container for c in exact.liquid] == ["steel_bowl"] and abs(_bowl_share(twin) - 0.80) < 1e-9
        # Unconfident readings, or too few of them for the window, move nothing.
        request = request.model_copy(update={"version": twin.version})
        assert not twin.resync(request, _weighed({"steel_bowl": 0.3}, confidence=0.1)).liquid
        assert not twin.resync(request, _weighed({"steel_bowl": 0.3}, count=2)).liquid
    finally:
        twin.close()


def test_a_bowl_weighed_while_the_cup_is_off_its_scale_takes_its_water_from_the_cup():
    twin = DigitalTwin(TwinConfig(), "c0", SECRET.encode())
    try:
        twin.reset("ep", TASK, 0)
        count = len(twin.world.particle_ids)
        request = ResyncRequest(episode_id="ep", version=twin.version, after=0.0)
        reply = twin.resync(request, _weighed({"steel_bowl": 0.5}))  # only the bowl: the cup is held
        (bowl,) = reply.liquid
        assert (bowl.container, bowl.moved) == ("steel_bowl", round(0.5 * count))
        assert abs(_bowl_share(twin) - 0.5) <= 1.0 / count
        state = twin.snapshot()
        poses = {b.name: (np.array(b.position), np.array(b.orientation)) for b in state.bodies}
        cup = liquid.shares(twin.task, twin.scene, poses, np.array(state.particles))["green_cup"]
        assert abs(cup - 0.5) <= 1.0 / count  # what the bowl took came out of the cup, none from nowhere
    finally:
        twin.close()


def test_with_resync_liquid_off_the_twins_water_is_its_own_simulation():
    twin = DigitalTwin(TwinConfig(resync_liquid=False), "c0", SECRET.encode())
    try:
        twin.reset("ep", TASK, 0)
        request = ResyncRequest(episode_id="ep", version=twin.version, after=0.0)
        reply = twin.resync(request, _weighed({"steel_bowl": 0.85}))
        assert not reply.liquid and reply.grant is None and _bowl_share(twin) == 0.0
    finally:
        twin.close()


async def test_the_sim_source_weighs_the_world_over_zenoh_and_the_twin_pours_as_weighed(
    start_service, client_bus, tmp_path: Path, endpoint: str
):
    project = make_config(tmp_path, endpoint, "perception=[{name='sim', source='sim', liquid_noise=0.0}]")
    twin = await start_service(TwinService, "main", project)
    await start_service(PerceptionService, "sim", project)
    reset = await client_bus.request(
        keys.TWIN_RESET.key("c0", "main"),
        keys.TWIN_RESET,
        ResetRequest(episode_id="ep", task=TASK, seed=0),
        TIMEOUT,
    )
    task = tasks.load_task(TASK)
    world = World(reset.scene)  # the executor's world, as it would publish its truth: 95 of 120 in the bowl
    try:
        world.set_particle_positions(_poured(world, task, reset.scene, 95))
        truth = _truth(world, reset.scene, 1)
    finally:
        world.close()
    world_key = keys.EXEC_WORLD.key("c0", "main")

    async def heard() -> bool:
        client_bus.publish(world_key, keys.EXEC_WORLD, truth)
        return twin.observations.sources() == ["sim"]

    await eventually(heard, "the twin hearing the sim source's frames", timeout=TIMEOUT)
    reply = await client_bus.request(
        keys.TWIN_RESYNC.key("c0", "main"),
        keys.TWIN_RESYNC,
        ResyncRequest(episode_id="ep", version=reset.state.version, after=time.time(), world_seq=1),
        TIMEOUT,
    )
    assert not reply.halt, reply.halt
    bowl = {c.container: c for c in reply.liquid}["steel_bowl"]
    assert (bowl.source, bowl.believed, bowl.moved) == ("sim", 0.0, 95)
    assert bowl.observed == round(95 / 120, 4)
    poses = {b.name: (np.array(b.position), np.array(b.orientation)) for b in reply.state.bodies}
    assert liquid.shares(task, reset.scene, poses, np.array(reply.state.particles))["steel_bowl"] == 95 / 120
    assert reply.grant is not None and reply.state.version == reset.state.version + 1
    assert not judge_completion(task, reset.scene, reply.state).complete  # 79 %: not poured yet
