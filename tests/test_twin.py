"""The digital twin's planning state: seeded resets, the whole-segment filter and its prefix rule, the validation
gate with bit-identical rollback, and validation tokens that bind exactly what was validated."""

from __future__ import annotations

import json

import numpy as np
import pybullet as pb
import pytest

from services.cli.bench import filter as filter_bench
from services.cli.bench import physics as physics_bench
from services.twin.twin import DigitalTwin
from shared import tasks, tokens
from shared.errors import MessageError, StaleStateError, TokenError
from shared.geometry import (
    quat_angle,
    quat_from_yaw,
    quat_multiply,
    quat_to_matrix,
    rigid_transfer,
    wrap_angle,
    yaw_of,
)
from shared.messages import FilterRequest, OrientationRelation, Proposal, Segment, ValidateRequest
from shared.settings.twin import TwinConfig
from shared.sim import cell, ur5e
from tests.conftest import twin_after

SECRET = b"k" * 32


def raw_state(twin: DigitalTwin) -> tuple:
    """Everything PyBullet knows about the scene, for exact comparisons."""
    world = twin.world
    assert world is not None
    c = world.client
    bodies = tuple(
        (pb.getBasePositionAndOrientation(i, physicsClientId=c), pb.getBaseVelocity(i, physicsClientId=c))
        for i in sorted(world.ids.values())
    )
    joints = tuple(
        tuple(pb.getJointState(world.robot, j, physicsClientId=c)[:2])
        for j in range(pb.getNumJoints(world.robot, physicsClientId=c))
    )
    constraints = tuple(
        pb.getConstraintInfo(pb.getConstraintUniqueId(k, physicsClientId=c), physicsClientId=c)[:7]
        for k in range(pb.getNumConstraints(physicsClientId=c))
    )
    grasp = None if world.grasp_in_tcp is None else tuple(world.grasp_in_tcp.ravel())
    return bodies, joints, constraints, world.attached, grasp, world.gripper_closed, tuple(world.q)


@pytest.fixture
def twin():
    t = DigitalTwin(TwinConfig(), "c0", SECRET)
    t.reset("ep", "sponge_stacking", 0)
    yield t
    t.close()


def _filter(twin: DigitalTwin, *targets, stage: int = 0, **fields):
    proposals = [Proposal(id=i + 1, target=tuple(t)) for i, t in enumerate(targets)]
    return twin.filter(
        FilterRequest(episode_id="ep", version=twin.version, stage=stage, proposals=proposals, **fields)
    )


def _grasp(twin: DigitalTwin) -> None:
    """Bring the gripper around the yellow sponge and close it, through the twin's public operations."""
    goal = twin.stage_goal(0)
    for target, gripper in ((goal.tcp_position + [0, 0, 0.08], "none"), (goal.tcp_position, "close")):
        outcome = _filter(twin, target).outcomes[0]
        assert outcome.status == "ok", outcome.reason
        reply = twin.validate(
            ValidateRequest(episode_id="ep", version=twin.version, segment=outcome.segment, gripper=gripper)
        )
        assert reply.ok, reply.reason
    assert twin.world.attached == "yellow_sponge"


def test_reset_is_deterministic_by_seed_and_the_task_is_not_done_at_reset():
    a, b, c = (DigitalTwin(TwinConfig(), "c0", SECRET) for _ in range(3))
    try:
        sa = a.reset("e", "sponge_stacking", 3).state
        sb = b.reset("e", "sponge_stacking", 3).state
        sc = c.reset("e", "sponge_stacking", 4).state
        assert sa.bodies == sb.bodies and sa.joints == sb.joints
        assert sa.bodies != sc.bodies
        assert not a.task_success()
    finally:
        for t in (a, b, c):
            t.close()


def test_a_segment_into_the_table_keeps_the_prefix_before_the_first_violation(twin):
    start = np.array(twin.snapshot().tcp.position)
    target = np.array([start[0], start[1], 0.60])
    outcome = _filter(twin, target, stage=1).outcomes[0]
    full = twin.interpolate(
        Proposal(id=1, target=tuple(target)), start, np.array(twin.snapshot().tcp.orientation), None
    )
    # The fingertips reach below the TCP; they touch the table when the TCP is this low.
    limit = cell.TABLE_HEIGHT + ur5e.FINGERTIP_BELOW_TCP - twin.config.contact_slop
    first_bad = int(np.argmax(full.waypoints[:, 2] < limit))
    assert outcome.status == "prefix"
    assert outcome.reason == f"prefix:collision:table@{first_bad}"
    np.testing.assert_array_equal(outcome.segment.waypoints, full.waypoints[:first_bad])


def test_a_turn_larger_than_one_segment_may_make_is_split_over_steps(twin):
    start = np.array(twin.snapshot().tcp.position)
    here = np.array(twin.snapshot().tcp.orientation)
    target = quat_multiply(quat_from_yaw(np.radians(150)), here)
    proposal = Proposal(id=1, target=tuple(start + [0.05, 0, 0]))
    first = twin.interpolate(proposal, start, here, target)
    assert np.degrees(quat_angle(here, first.orientations[-1])) == pytest.approx(120, abs=1e-3)
    assert np.degrees(quat_angle(first.orientations[-1], target)) == pytest.approx(30, abs=1e-3)
    rest = twin.interpolate(proposal, first.waypoints[-1], first.orientations[-1], target)
    assert quat_angle(rest.orientations[-1], target) < 1e-9


def test_a_segment_blocked_at_once_is_dropped_and_every_candidate_keeps_its_id(twin):
    goal = twin.stage_goal(0)
    # Hover just above the table, then aim into it: violated at the first waypoint.
    low = goal.tcp_position + np.array([0.12, 0.0, 0.0])
    outcome = _filter(twin, low).outcomes[0]
    assert outcome.status in ("ok", "prefix")
    reply = twin.validate(
        ValidateRequest(episode_id="ep", version=twin.version, segment=outcome.segment, gripper="none")
    )
    assert reply.ok, reply.reason
    here = np.array(twin.snapshot().tcp.position)
    outcomes = _filter(twin, here + [0, 0, -0.05], here + [0, 0, 0.05], here + [0.03, 0, 0.02]).outcomes
    assert [o.id for o in outcomes] == [1, 2, 3]
    assert outcomes[0].status == "dropped" and outcomes[0].reason.startswith("dropped:collision:table")
    assert outcomes[1].reason == "ok"


def test_filtering_leaves_the_state_exactly_as_it_was(twin):
    _grasp(twin)
    before = raw_state(twin)
    here = np.array(twin.snapshot().tcp.position)
    _filter(twin, here + [0.1, 0.05, 0.1], here + [-0.2, 0, -0.1], here + [0, 0.3, 0.2], stage=1)
    assert raw_state(twin) == before


def test_a_rejected_validation_restores_the_state_bit_for_bit(twin):
    _grasp(twin)
    before = raw_state(twin)
    version = twin.version
    here = np.array(twin.snapshot().tcp.position)
    # The held sponge driven through the table: the filter would prune it; the gate must refuse it too.
    waypoints = np.linspace(here, here + [0.0, 0.0, -0.08], 9)
    segment = Segment(
        id=1, waypoints=waypoints, orientations=np.tile(twin.snapshot().tcp.orientation, (9, 1))
    )
    reply = twin.validate(ValidateRequest(episode_id="ep", version=version, segment=segment, gripper="open"))
    assert not reply.ok and "table" in reply.reason
    assert twin.version == version
    assert raw_state(twin) == before
    # ... and it keeps behaving like a twin that never tried: the same next step gives the same state.
    twin.world.step(20)
    after_rollback = raw_state(twin)
    fresh = DigitalTwin(TwinConfig(), "c0", SECRET)
    try:
        fresh.reset("ep", "sponge_stacking", 0)
        _grasp(fresh)
        fresh.world.step(20)
        assert raw_state(fresh) == after_rollback
    finally:
        fresh.close()


def test_closing_on_nothing_is_a_recorded_no_op(twin):
    here = np.array(twin.snapshot().tcp.position)
    outcome = _filter(twin, here + [0, 0, -0.02]).outcomes[0]
    reply = twin.validate(
        ValidateRequest(episode_id="ep", version=twin.version, segment=outcome.segment, gripper="close")
    )
    assert reply.ok and reply.reason == "ok:closed_on_nothing" and reply.grasped is None
    assert twin.world.attached is None


def test_the_token_binds_the_exact_segment_gripper_and_versions(twin):
    here = np.array(twin.snapshot().tcp.position)
    outcome = _filter(twin, here + [0.05, 0.0, -0.05]).outcomes[0]
    reply = twin.validate(
        ValidateRequest(episode_id="ep", version=twin.version, segment=outcome.segment, gripper="none")
    )
    grant = reply.validated
    assert grant is not None and grant.to_version == grant.from_version + 1 == twin.version
    tokens.verify(grant, SECRET, ttl_s=60)
    moved = grant.segment.waypoints.copy()
    moved[3, 0] += 1e-9
    tampered = [
        grant.model_copy(update={"segment": grant.segment.model_copy(update={"waypoints": moved})}),
        grant.model_copy(update={"gripper": "close"}),
        grant.model_copy(update={"to_version": grant.to_version + 1}),
        grant.model_copy(update={"episode_id": "other"}),
    ]
    for forged in tampered:
        with pytest.raises(TokenError):
            tokens.verify(forged, SECRET, ttl_s=60)
    with pytest.raises(TokenError):
        tokens.verify(grant, b"another-secret-0123456789", ttl_s=60)
    with pytest.raises(TokenError, match="old"):
        tokens.verify(grant, SECRET, ttl_s=60, now=grant.issued_at + 3600)


def test_requests_for_a_stale_version_are_refused(twin):
    here = np.array(twin.snapshot().tcp.position)
    with pytest.raises(StaleStateError, match="v0"):
        twin.filter(
            FilterRequest(episode_id="ep", version=0, stage=0, proposals=[Proposal(id=1, target=tuple(here))])
        )
    with pytest.raises(StaleStateError, match="episode"):
        twin.filter(
            FilterRequest(
                episode_id="x", version=twin.version, stage=0, proposals=[Proposal(id=1, target=tuple(here))]
            )
        )


def test_the_scripted_solution_achieves_the_task_in_the_twin(twin):
    _grasp(twin)
    goal = twin.stage_goal(1)
    for target, gripper in (
        (np.array(twin.snapshot().tcp.position) + [0, 0, 0.1], "none"),
        (goal.tcp_position + [0, 0, 0.06], "none"),
        (goal.tcp_position, "open"),
    ):
        # The relation the evaluators would judge (here the truth): the twin turns it into the TCP's target.
        relation = tasks.true_relation(twin.task, 1, twin.scene, twin.snapshot())
        outcome = _filter(twin, target, stage=1, relation=relation).outcomes[0]
        assert outcome.status == "ok", outcome.reason
        reply = twin.validate(
            ValidateRequest(episode_id="ep", version=twin.version, segment=outcome.segment, gripper=gripper)
        )
        assert reply.ok, reply.reason
    assert reply.released == "yellow_sponge"
    assert reply.task_success and twin.task_success()
    ok, detail = tasks.succeeded(
        twin.task, twin.scene, {n: twin.world.pose(n) for n in twin.world.movable()}, None
    )
    assert ok, detail


def test_a_segment_that_hits_the_table_at_waypoint_17_keeps_waypoints_0_to_16(twin):
    # The fingertips are FINGERTIP_BELOW_TCP below the TCP: a contact deeper than the slop starts below this height.
    limit = cell.TABLE_HEIGHT + ur5e.FINGERTIP_BELOW_TCP - twin.config.contact_slop
    start = np.array(
        [0.0, -0.05, limit + 16 * 0.01 + 0.005]
    )  # waypoint 16 is 5 mm above it, waypoint 17 5 mm below
    outcome = _filter(twin, start, stage=1).outcomes[0]
    reply = twin.validate(
        ValidateRequest(episode_id="ep", version=twin.version, segment=outcome.segment, gripper="none")
    )
    assert reply.ok, reply.reason
    here = np.array(twin.snapshot().tcp.position)
    np.testing.assert_allclose(here, start, atol=1e-3)
    target = here + [0.0, 0.0, -0.25]  # 26 waypoints straight down at 1 cm
    outcome = _filter(twin, target, stage=1).outcomes[0]
    full = twin.interpolate(
        Proposal(id=1, target=tuple(target)), here, np.array(twin.snapshot().tcp.orientation), None
    )
    assert len(full.waypoints) == 26
    assert outcome.status == "prefix" and outcome.reason == "prefix:collision:table@17"
    assert len(outcome.segment.waypoints) == 17
    np.testing.assert_array_equal(outcome.segment.waypoints, full.waypoints[:17])


def test_the_filter_benchmark_reports_its_median(capsys):
    assert filter_bench.main(["--json", "--runs", "2"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["filter_ms"] > 0 and result["candidates"] == 8 and result["waypoints_per_candidate"] == 20
    # The benchmark's scene is seeded: some candidates are feasible, so a validation was timed (validate_ms is
    # None only where none was).
    assert result["outcomes"].get("ok", 0) >= 1 and result["validate_ms"] > 0, result


def test_the_physics_benchmark_times_a_step_of_each_world_and_the_waters_what_ifs(capsys):
    assert (
        physics_bench.main(
            ["--json", "--tasks", "sponge_stacking,water_pouring", "--settle", "5", "--steps", "5"]
        )
        == 0
    )
    result = json.loads(capsys.readouterr().out)
    sponge, water = result["tasks"]["sponge_stacking"], result["tasks"]["water_pouring"]
    assert sponge["particles"] == 0 and "what_if" not in sponge and sponge["us_per_step"] > 0
    assert water["particles"] == 120 and water["contacts"] > sponge["contacts"]
    assert set(water["what_if"]) == set(physics_bench.WHAT_IFS)
    assert water["what_if"]["half_the_particles"]["particles"] == 60
    assert result["command"].startswith("ag bench physics") and len(result["commit"]) == 40


def test_the_physics_benchmark_names_an_unknown_task(capsys):
    assert physics_bench.main(["--tasks", "nosuch"]) != 0
    assert "nosuch" in capsys.readouterr().err


def test_rcrm_keeps_the_grasp_alignment_and_drops_only_the_held_objects_rigid_transfer(twin):
    """AG-RCRM (``rigid_transfer=False``): the jaw still turns across the object to grasp it (the grasp convention);
    only the Eq. 4 transfer of a judged relation to the held object is off: the TCP keeps its orientation."""
    here = np.array(twin.snapshot().tcp.position)
    aligned = _filter(twin, here + [0, 0, -0.02], stage=0).orientation_target
    without = _filter(twin, here + [0, 0, -0.02], stage=0, rigid_transfer=False).orientation_target
    assert aligned is not None and without == aligned  # the grasp's alignment, with or without the transfer
    assert quat_angle(np.array(aligned), np.array(twin.snapshot().tcp.orientation)) > np.radians(5)
    _grasp(twin)
    state = twin.snapshot()
    here = np.array(state.tcp.position)
    relation = OrientationRelation(kind="align", object_axis="+x", target_axis="+y")
    turned = _filter(twin, here + [0, 0, 0.05], stage=1, relation=relation)
    kept = _filter(twin, here + [0, 0, 0.05], stage=1, relation=relation, rigid_transfer=False)
    assert turned.orientation_target is not None and kept.orientation_target is None
    np.testing.assert_allclose(kept.outcomes[0].segment.orientations, [state.tcp.orientation] * len(
        kept.outcomes[0].segment.orientations), atol=1e-9)  # fmt: skip
    # With the transfer, the target is Eq. 4 of the object orientation the relation means.
    goal = tasks.object_orientation(relation, twin.task, 1, twin.scene, state)
    expected = rigid_transfer(goal, np.array(state.grasp.orientation))
    assert quat_angle(np.array(turned.orientation_target), expected) < 1e-9
    assert quat_angle(expected, np.array(state.tcp.orientation)) > np.radians(30)  # it does turn


@pytest.mark.parametrize(
    ("object_axis", "target_axis", "offset"),
    [("+x", "+x", 0), ("+x", "+y", 90), ("-y", "+x", 90), ("+y", "-x", 90), ("-x", "+x", 180)],
)
def test_an_align_relation_turns_the_held_object_to_it_through_the_eq4_target(
    twin, object_axis, target_axis, offset
):
    """The evaluator's answer (object axis along reference axis) becomes W_R_O*, Eq. 4 makes it W_R_E*, and after
    the validated segments the held sponge's yaw relative to the reference is what the relation means."""
    _grasp(twin)
    relation = OrientationRelation(kind="align", object_axis=object_axis, target_axis=target_axis)
    assert relation.yaw_offset_deg == offset
    for _ in range(2):  # a turn larger than one segment may make takes two
        here = np.array(twin.snapshot().tcp.position)
        outcome = _filter(twin, here + [0, 0, 0.03], stage=1, relation=relation).outcomes[0]
        assert outcome.status == "ok", outcome.reason
        reply = twin.validate(ValidateRequest(episode_id="ep", version=twin.version, segment=outcome.segment))
        assert reply.ok, reply.reason
    held = yaw_of(twin.world.pose("yellow_sponge")[1])
    reference = yaw_of(twin.world.pose("blue_sponge")[1])
    assert abs(np.degrees(wrap_angle(held - reference - np.radians(offset)))) < 1.5


def test_a_relation_of_the_wrong_kind_for_the_stage_is_refused(twin):
    _grasp(twin)
    here = np.array(twin.snapshot().tcp.position)
    with pytest.raises(MessageError, match="asks for align relation"):
        _filter(twin, here + [0, 0, 0.03], stage=1, relation=OrientationRelation(kind="tilt", tilt_deg=90))


def test_the_filter_lets_a_motion_keep_or_leave_a_contact_the_state_already_has():
    """A committed state may end with a finger pressed a little into a neighbour (the physics gate allows
    physics_margin more than the sweep's slop). The sweep judges what a motion does: sliding along that contact no
    deeper, or leaving it, is kept; pressing deeper is dropped. (Before, every motion out of such a state was dropped
    at its first waypoint: an episode stuck beside the tape holder, six steps with nothing feasible.)"""
    twin = twin_after("sponge_stacking", 0, 0)
    try:
        world = twin.world
        position, orientation = world.tcp()
        jaw = quat_to_matrix(orientation)[:, 1]
        _, turned = world.pose("blue_sponge")
        depth = 0.0
        for k in range(300):  # slide the blue sponge along the jaw axis until it is 2 mm into a finger
            beside = position + jaw * (0.15 - 0.0005 * k)
            beside[2] = position[2] - ur5e.FINGERTIP_BELOW_TCP + 0.01
            world.set_pose("blue_sponge", beside, turned)
            pb.performCollisionDetection(physicsClientId=world.client)
            touching = [
                c.distance for c in world.current_contacts([world.robot]) if "blue_sponge" in (c.a, c.b)
            ]
            depth = -min(touching, default=0.0)
            if depth > 0.002:
                break
        assert TwinConfig().contact_slop < depth < TwinConfig().contact_slop + TwinConfig().physics_margin
        toward = 1.0 if np.dot(beside - position, jaw) > 0 else -1.0
        proposals = [
            Proposal(id=1, target=tuple(position + [0.0, 0.0, 0.03])),  # up, sliding along the sponge's side
            Proposal(id=2, target=tuple(position + toward * 0.02 * jaw)),  # into the sponge
            Proposal(id=3, target=tuple(position - toward * 0.02 * jaw)),  # away from it
        ]
        reply = twin.filter(
            FilterRequest(episode_id="ep", version=twin.version, stage=0, proposals=proposals)
        )
        status = {o.id: o.reason for o in reply.outcomes}
        assert status[1] == "ok" and status[3] == "ok", status
        assert status[2] == "dropped:collision:blue_sponge", status
    finally:
        twin.close()
