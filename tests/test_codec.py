"""The wire codec: every message type round-trips, and bad payloads are refused with the field named."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from shared.codec import SCHEMA_VERSION, decode, encode
from shared.errors import MessageError
from shared.messages import (
    AssessRequest,
    ErrorReply,
    FilterRequest,
    HealthRequest,
    Pose,
    Proposal,
    RenderReply,
    Segment,
    StageInfo,
    TaskContext,
    ViewImage,
)


def _segment(n: int = 4) -> Segment:
    waypoints = np.linspace([0.0, 0.0, 0.9], [0.1, 0.0, 0.9], n)
    return Segment(id=3, waypoints=waypoints, orientations=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)))


CONTEXT = TaskContext(
    task="t", instruction="do it", stage=StageInfo(index=0, count=2, name="grasp", description="d")
)

ROUND_TRIP = [
    pytest.param(HealthRequest(), id="empty"),
    pytest.param(ErrorReply(code="bad_request", message="x"), id="error-reply"),
    pytest.param(Pose(position=(0.1, 0.2, 0.3), orientation=(0.0, 0.0, 0.0, 1.0)), id="pose-tuples"),
    pytest.param(
        FilterRequest(episode_id="e", version=3, stage=1, proposals=[Proposal(id=1, target=(0.1, 0, 0.8))]),
        id="nested-list",
    ),
    pytest.param(_segment(), id="numpy-arrays"),
    pytest.param(
        RenderReply(
            version=1,
            worker="w",
            images=[ViewImage(view=2, png=b"\x89PNG..", width=4, height=3)],
            elapsed_ms=1.5,
        ),
        id="bytes",
    ),
    pytest.param(
        AssessRequest(
            episode_id="e",
            step=0,
            version=1,
            kind="view",
            task=CONTEXT,
            segments=[_segment()],
            views=[1],
            images=[b"img"],
        ),
        id="assess-request",
    ),
]


@pytest.mark.parametrize("message", ROUND_TRIP)
def test_round_trip_is_exact(message):
    decoded = decode(encode(message), type(message))
    assert type(decoded) is type(message)
    assert encode(decoded) == encode(message)


def test_arrays_keep_dtype_shape_and_values():
    segment = _segment(7)
    decoded = decode(encode(segment), Segment)
    assert decoded.waypoints.shape == (7, 3) and decoded.waypoints.dtype == np.float64
    np.testing.assert_array_equal(decoded.waypoints, segment.waypoints)


def _envelope(type_name: str, body: object, schema: int = SCHEMA_VERSION) -> bytes:
    return msgpack.packb({"type": type_name, "schema": schema, "body": body}, use_bin_type=True)


BAD = [
    pytest.param(b"\xc1 not msgpack", "not msgpack", id="garbage"),
    pytest.param(msgpack.packb([1, 2]), "envelope", id="not-an-envelope"),
    pytest.param(
        _envelope("ErrorReply", {"code": "x", "message": "y"}), "expected a Proposal message", id="wrong-type"
    ),
    pytest.param(
        _envelope("Proposal", {"id": 1, "target": [0, 0, 0]}, schema=99),
        "schema version 99",
        id="future-schema",
    ),
    pytest.param(_envelope("Proposal", {"id": 0, "target": [0, 0, 0]}), "Proposal.id", id="out-of-range"),
    pytest.param(_envelope("Proposal", {"id": 1, "target": [0, 0]}), "Proposal.target", id="short-tuple"),
    pytest.param(
        _envelope("Proposal", {"id": 1, "target": [0, 0, 0], "evil": 1}), "Proposal.evil", id="extra-field"
    ),
    pytest.param(_envelope("Proposal", {"target": [0, 0, 0]}), "Proposal.id", id="missing-field"),
]


@pytest.mark.parametrize(("payload", "expected"), BAD)
def test_bad_payloads_are_refused_with_the_field_named(payload, expected):
    with pytest.raises(MessageError, match=expected):
        decode(payload, Proposal)


def test_arrays_with_nan_or_wrong_shape_are_refused():
    body = {"id": 1, "waypoints": [[0.0, 0.0, float("nan")], [0, 0, 1]], "orientations": [[0, 0, 0, 1]] * 2}
    with pytest.raises(MessageError, match="NaN"):
        decode(_envelope("Segment", body), Segment)
    body = {"id": 1, "waypoints": [[0.0, 0.0], [0, 0]], "orientations": [[0, 0, 0, 1]] * 2}
    with pytest.raises(MessageError, match=r"shape \(n, 3\)"):
        decode(_envelope("Segment", body), Segment)


def test_object_arrays_cannot_be_smuggled_in_an_extension():
    header = msgpack.packb(["|O", [1]])
    payload = _envelope(
        "Segment", {"id": 1, "waypoints": msgpack.ExtType(1, header + b"\x00" * 8), "orientations": []}
    )
    with pytest.raises(MessageError, match="not allowed"):
        decode(payload, Segment)
