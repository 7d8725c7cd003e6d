"""A body the robot knocked over is re-registered where it lies and grasped again (issue 30 §3); a body nobody
touched that is seen past the safety bound still halts. The twin's gate and the simulated world record what the robot
touched; the twin takes a touched body where it is seen; the loop goes back to the stage that grasps it."""

from __future__ import annotations

import numpy as np

from services.control import rules
from services.executor.backends import Observation
from services.executor.service import divergence_from
from services.twin.twin import DigitalTwin
from shared import tasks
from shared.geometry import pose_matrix, quat_from_axis_angle, quat_multiply
from shared.messages import BodyState, Pose, ResyncRequest
from shared.settings.twin import TwinConfig
from shared.sim.world import World

from .conftest import SECRET, twin_after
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
