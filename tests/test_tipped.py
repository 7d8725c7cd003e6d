"""A body the robot knocked over is re-registered where it lies and grasped again (issue 30 §3); a body nobody
touched that is seen past the safety bound still halts. The twin's gate and the simulated world record what the robot
touched; the twin takes a touched body where it is seen; the loop goes back to the stage that grasps it. A whole
episode through every service shows a tape knocked off its holder grasped again."""

from __future__ import annotations

import asyncio
import time

import httpx
import numpy as np
import pytest

from services.control import rules
from services.control.service import ControlService
from services.evaluator.service import EvaluatorService
from services.executor.backends import Observation
from services.executor.service import ExecutorService, divergence_from
from services.fusion.service import FusionService
from services.twin.service import TwinService
from services.twin.twin import DigitalTwin
from shared import keys, tasks
from shared.bus import Bus
from shared.geometry import pose_matrix, quat_from_axis_angle, quat_multiply
from shared.messages import BodyState, ObservedPose, PerceptionFrame, Pose, ResyncRequest, TwinState
from shared.settings.project import ProjectConfig
from shared.settings.twin import TwinConfig
from shared.sim import cell
from shared.sim.world import World

from .conftest import SECRET, ended, episode_until, eventually, twin_after, whole_episode
from .test_resync import frames


def _tipped_pose(position, orientation, shift=(0.0, 0.12, 0.0)) -> np.ndarray:
    """The pose of a body knocked onto its side: turned 90 degrees about x and pushed along the table."""
    turned = quat_multiply(quat_from_axis_angle((1.0, 0.0, 0.0), np.pi / 2), np.asarray(orientation))
    return pose_matrix(np.asarray(position) + shift, turned)


def test_a_body_the_robot_touched_is_taken_where_it_lies_and_one_nobody_touched_still_halts():
    # The reference solution grasped the yellow sponge, carried it onto the blue one and let go: the gate's physics
    # saw the robot touch the yellow sponge, and the yellow sponge (held) touch the blue one.
    twin = twin_after("sponge_stacking", 0, 2)
    try:
        version = twin.version
        seen = _tipped_pose(*twin.world.pose("yellow_sponge"))
        request = ResyncRequest(episode_id="ep", version=version, after=0.0)
        reply = twin.resync(request, frames("cam", "yellow_sponge", seen))
        assert not reply.halt, reply.halt
        (correction,) = reply.corrections
        assert correction.body == "yellow_sponge" and correction.tipped
        assert correction.rotation_deg > 45 and correction.position_m > 0.1  # both past the bound
        assert reply.grant is not None and twin.version == version + 1
        # Looked at since: the touch is spent, so the next body seen past the bound, untouched since, halts.
        far = pose_matrix(*twin.world.pose("blue_sponge"))
        far[:3, 3] += (0.2, 0.0, 0.0)
        again = twin.resync(
            request.model_copy(update={"version": twin.version}), frames("cam", "blue_sponge", far)
        )
        assert "safety bound" in again.halt and not again.corrections
    finally:
        twin.close()


def test_a_body_the_executor_saw_touched_is_taken_too_and_the_twin_alone_halts():
    twin = twin_after("sponge_stacking", 0, 0)  # nothing validated yet: the gate saw no touch
    try:
        seen = _tipped_pose(*twin.world.pose("blue_sponge"))
        request = ResyncRequest(episode_id="ep", version=twin.version, after=0.0)
        untouched = twin.resync(request, frames("cam", "blue_sponge", seen))
        assert "safety bound" in untouched.halt and twin.version == request.version
        # The simulated world measured the robot touching it (ExecuteReply.touched, passed on by control).
        told = request.model_copy(update={"touched": ["blue_sponge"]})
        touched = twin.resync(told, frames("cam", "blue_sponge", seen))
        assert not touched.halt and [c.tipped for c in touched.corrections] == [True]
    finally:
        twin.close()
    # [twin] resync_take_tipped = false: the behaviour before issue 30, the same body halts however it was touched.
    before = DigitalTwin(TwinConfig(resync_take_tipped=False), "c0", SECRET.encode())
    try:
        before.reset("ep", "sponge_stacking", 0)
        told = ResyncRequest(episode_id="ep", version=before.version, after=0.0, touched=["blue_sponge"])
        assert "safety bound" in before.resync(told, frames("cam", "blue_sponge", seen)).halt
    finally:
        before.close()


def test_the_world_tells_which_bodies_the_robot_touches():
    scene = tasks.load_task("sponge_stacking").reset(0)
    world = World(scene)
    try:
        world.step(5)
        assert world.touched_by_robot() == set()  # the arm at home touches nothing
        position, orientation = world.tcp()
        # Against the fingers (between the open pads it would touch nothing).
        world.set_pose("yellow_sponge", np.asarray(position) + (0.0, 0.0, 0.06), np.asarray(orientation))
        world.step(1)
        assert "yellow_sponge" in world.touched_by_robot()
    finally:
        world.close()


def test_the_loop_goes_back_to_the_stage_that_grasps_a_knocked_over_body():
    tape = tasks.load_task("tape_stacking")  # grasp_red, place_red, grasp_blue, place_blue
    red = {"corrections": [{"body": "red_tape", "tipped": True}]}
    assert rules.regrasp_stage(tape, 1, None, red) == 0  # knocked off while placing it: grasp it again
    assert rules.regrasp_stage(tape, 3, None, red) == 0  # knocked off the holder while placing the blue one
    assert rules.regrasp_stage(tape, 0, None, red) == 0  # knocked over while grasping it: the stage afresh
    assert rules.regrasp_stage(tape, 3, "blue_tape", red) is None  # the gripper holds the blue one: go on
    blue = {"corrections": [{"body": "blue_tape", "tipped": True}]}
    assert rules.regrasp_stage(tape, 1, None, blue) is None  # its grasp is still ahead
    moved = {"corrections": [{"body": "red_tape", "tipped": False}]}
    assert rules.regrasp_stage(tape, 1, None, moved) is None  # a correction within the bound changes no stage


def test_an_exact_re_registration_moves_a_body_however_little_it_is_off():
    """The completion check re-registers exactly: a body 3 mm off, which the usual 5 mm threshold leaves where the
    twin believes it, moves to where it is seen."""
    twin = twin_after("sponge_stacking", 0, 0)
    try:
        pose = pose_matrix(*twin.world.pose("blue_sponge"))
        pose[:3, 3] += (0.003, 0.0, 0.0)
        request = ResyncRequest(episode_id="ep", version=twin.version, after=0.0)
        assert not twin.resync(request, frames("cam", "blue_sponge", pose)).corrections
        exact = twin.resync(request.model_copy(update={"exact": True}), frames("cam", "blue_sponge", pose))
        assert [c.body for c in exact.corrections] == ["blue_sponge"] and exact.grant is not None
        assert np.allclose(twin.world.pose("blue_sponge")[0], pose[:3, 3], atol=5e-4)
    finally:
        twin.close()


def test_the_executor_leaves_a_body_the_robot_touched_to_re_registration_and_halts_on_any_other():
    twin = twin_after("sponge_stacking", 0, 0)
    try:
        predicted = twin.snapshot()
    finally:
        twin.close()
    knocked = [
        BodyState(name=b.name, position=(b.position[0] + 0.15, *b.position[1:]), orientation=b.orientation)
        if b.name == "yellow_sponge"
        else b
        for b in predicted.bodies
    ]
    seen = Observation(
        tcp=Pose(position=predicted.tcp.position, orientation=predicted.tcp.orientation), bodies=knocked
    )
    assert (
        divergence_from(seen, predicted, set()).worst_object == "yellow_sponge"
    )  # 150 mm: the monitor halts
    exempt = divergence_from(seen, predicted, {"yellow_sponge"})  # the robot touched it: re-registration's
    assert exempt.objects_m < 0.001 and exempt.worst_object != "yellow_sponge"


def test_a_held_body_seen_askew_in_the_hand_past_the_bound_is_corrected_in_the_grip():
    """A grasp that closed on its body askew (seen in a study: a screwdriver 36 mm / 46 deg from the twin's belief,
    in the hand): the robot holds it, so it was touched; it is corrected relative to the gripper, not a halt."""
    twin = twin_after("sponge_stacking", 0, 1)  # the yellow sponge is held
    try:
        seen = _tipped_pose(*twin.world.pose("yellow_sponge"), shift=(0.0, 0.0, 0.0))
        request = ResyncRequest(episode_id="ep", version=twin.version, after=0.0)
        reply = twin.resync(request, frames("cam", "yellow_sponge", seen))
        assert not reply.halt, reply.halt
        (correction,) = reply.corrections
        assert correction.held and correction.tipped and correction.rotation_deg > 45
        assert twin.world.attached == "yellow_sponge"  # still in the hand, where it is seen
    finally:
        twin.close()


class KnockingCamera:
    """A perception peer that agrees with the twin, except once: after the robot let go of the red tape on its holder,
    it sees the tape knocked off, lying flat on the table 12 cm away and turned (past the 10 cm safety bound), until
    the twin believes it there too. It publishes ``PerceptionFrame``s at 20 Hz on its own key, as any camera does."""

    SOURCE = "cam"
    SHIFT = (0.0, -0.12, 0.0)  # metres: where the knocked tape lies, from where it was let go

    def __init__(self, bus: Bus, cell: str) -> None:
        self.bus = bus
        self.key = keys.PERCEPTION_POSES.key(cell, self.SOURCE)
        self.state: TwinState | None = None
        self.flat: tuple[float, ...] | None = None  # the tape's orientation lying on the table (as reset)
        self.held = False  # the twin has held the red tape
        self.knocked: Pose | None = None  # where the tape lies once knocked off
        self.taken = False  # the twin believes it there
        self.seq = 0

    async def on_state(self, _key: str, state: TwinState) -> None:
        self.state = state
        body = state.body("red_tape")
        if self.flat is None:
            self.flat = body.orientation
        if state.attached == "red_tape":
            self.held = True
        elif self.held and self.knocked is None:
            assert self.flat is not None
            position = np.array(body.position) + self.SHIFT
            position[2] = cell.TABLE_HEIGHT + tasks.load_task("tape_stacking").object("red_tape").height / 2
            turned = quat_multiply(quat_from_axis_angle((0.0, 0.0, 1.0), 0.5), np.array(self.flat))
            self.knocked = Pose(position=tuple(position), orientation=tuple(turned))
        elif self.knocked is not None and not self.taken:
            self.taken = float(np.linalg.norm(np.array(body.position) - self.knocked.position)) < 0.01

    def frame(self) -> PerceptionFrame | None:
        state = self.state
        if state is None:
            return None
        poses = []
        for body in state.bodies:
            if body.joint is not None:
                continue
            pose = Pose(position=body.position, orientation=body.orientation)
            if body.name == "red_tape" and self.knocked is not None and not self.taken:
                pose = self.knocked
            poses.append(ObservedPose(body=body.name, pose=pose, confidence=0.9))
        self.seq += 1
        return PerceptionFrame(
            source=self.SOURCE, seq=self.seq, stamp=time.time(), episode_id=state.episode_id, poses=poses
        )

    async def run(self) -> None:
        while True:
            frame = self.frame()
            if frame is not None:
                self.bus.publish(self.key, keys.PERCEPTION_POSES, frame)
            await asyncio.sleep(0.05)


@pytest.mark.slow
async def test_a_tape_the_robot_knocked_over_is_re_registered_and_grasped_again(
    start_service, client_bus, config
):
    """A whole tape_stacking episode through every service on Zenoh (twin, fusion, the oracle, a dry-run executor,
    control) with a camera peer that sees the red tape knocked over once the robot let go of it. The twin takes it
    where it lies (the robot touched it: it held it), the loop goes back to grasp_red, and the oracle grasps it
    again. Slow: a whole episode of about 50 steps through every service (25-30 s)."""
    data = config.model_dump()
    data["perception"] = []  # the camera is this test's peer
    data["twin"]["resync"] = True
    data["fusion"]["render"] = False
    data["planner"]["max_steps"] = 80
    project = ProjectConfig.model_validate(data)
    camera = KnockingCamera(client_bus, project.cell)
    client_bus.subscribe(keys.TWIN_STATE.key(project.cell, "main"), TwinState, camera.on_state)
    publishing = asyncio.create_task(camera.run())
    try:
        for service, instance in (
            (TwinService, "main"),
            (EvaluatorService, "oracle"),
            (FusionService, "main"),
            (ExecutorService, "main"),
        ):
            await start_service(service, instance, project)
        control = await start_service(ControlService, "main", project)
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{control.port}", timeout=30) as client:
            response = await client.post(
                "/episodes", json={"task": "tape_stacking", "seed": 0, "backend": "dry-run"}
            )
            assert response.status_code == 201, response.text
            episode = response.json()["id"]

            async def grasps() -> int:
                steps = (await client.get(f"/episodes/{episode}/steps", params={"limit": 1000})).json()
                return sum("grasped red_tape" in s["outcome"] for s in steps)

            await eventually(
                grasps,
                "the red tape grasped a second time",
                timeout=240,
                interval=0.5,
                until=lambda n: n >= 2,
            )
            await client.post(f"/episodes/{episode}/abort")
            await episode_until(client, episode, ended, timeout=60)
            record = await whole_episode(client, episode)
    finally:
        publishing.cancel()
    steps = record["steps"]
    tipped = [
        s for s in steps if any(c.get("tipped") for c in (s.get("resync") or {}).get("corrections", []))
    ]
    assert len(tipped) == 1, [s["outcome"] for s in steps]
    (correction,) = tipped[0]["resync"]["corrections"]
    assert (
        correction["body"] == "red_tape" and correction["position_m"] > 0.10
    )  # past the bound: taken, no halt
    released = [s["index"] for s in steps if "released red_tape" in s["outcome"]]
    grasped = [s["index"] for s in steps if "grasped red_tape" in s["outcome"]]
    assert len(grasped) == 2 and grasped[0] < released[0] < tipped[0]["index"] < grasped[1]
    # From the re-registration on, the loop is back in grasp_red (stage 0) until it holds the tape again.
    between = [s for s in steps if tipped[0]["index"] <= s["index"] <= grasped[1]]
    assert {s["stage"] for s in between} == {0}, [(s["index"], s["stage"], s["outcome"]) for s in between]
    assert record["status"] == "aborted"  # it went on, and this test ended it
