"""Validation tokens: the twin's HMAC over exactly what the executor may do.

A token binds the cell, the episode, the scene hash, the state transition (``from_version`` -> ``to_version``), the
exact waypoints and orientations (their float64 bytes), the gripper command, a nonce and the issue time. Only the twin
and the executor know the secret, read from the environment variable ``[security] token_secret_env`` names; it never
travels in a message. Changing one bit of a waypoint, the gripper command or a version breaks the token; the executor
refuses replays by the version chain and by remembering nonces.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import time

import msgpack
import numpy as np
from pydantic import Field

from shared.codec import encode
from shared.config import ConfigModel
from shared.errors import ConfigError, TokenError
from shared.logging import register_secret
from shared.messages import Gripper, Segment, TwinState, ValidatedSegment

MIN_SECRET_LENGTH = 16


class SecuritySettings(ConfigModel):
    token_secret_env: str = Field(
        "AG_TOKEN_SECRET", description="environment variable holding the twin/executor secret"
    )
    token_ttl_s: float = Field(120.0, gt=0, description="a token older than this is refused")


def load_secret(settings: SecuritySettings) -> bytes:
    value = os.environ.get(settings.token_secret_env)
    if not value:
        raise ConfigError(
            f"the validation-token secret is missing: set the environment variable {settings.token_secret_env} "
            f"(at least {MIN_SECRET_LENGTH} characters, the same for the twin and the executor; `ag up` makes one)"
        )
    if len(value) < MIN_SECRET_LENGTH:
        raise ConfigError(
            f"{settings.token_secret_env} is too short: use at least {MIN_SECRET_LENGTH} characters"
        )
    register_secret(value)
    return value.encode()


def new_secret() -> str:
    return secrets.token_urlsafe(32)


def state_digest(state: TwinState) -> str:
    return hashlib.sha256(encode(state)).hexdigest()[:32]


def _canonical(grant: ValidatedSegment) -> bytes:
    if grant.segment is not None:
        waypoints = np.ascontiguousarray(grant.segment.waypoints, dtype="<f8").tobytes()
        orientations = np.ascontiguousarray(grant.segment.orientations, dtype="<f8").tobytes()
        segment_id = grant.segment.id
    else:
        waypoints = orientations = b""
        segment_id = 0
    return msgpack.packb(
        [
            "ag-token-v1",
            grant.kind,
            grant.cell,
            grant.episode_id,
            grant.scene_id,
            grant.from_version,
            grant.to_version,
            segment_id,
            waypoints,
            orientations,
            grant.gripper,
            grant.state_digest,
            grant.nonce,
            repr(float(grant.issued_at)),
        ],
        use_bin_type=True,
    )


def sign(grant: ValidatedSegment, secret: bytes) -> ValidatedSegment:
    token = hmac.new(secret, _canonical(grant), hashlib.sha256).hexdigest()
    return grant.model_copy(update={"token": token})


def issue(
    secret: bytes,
    *,
    kind: str,
    cell: str,
    episode_id: str,
    scene_id: str,
    from_version: int,
    to_version: int,
    state: TwinState,
    segment: Segment | None = None,
    gripper: Gripper = "none",
) -> ValidatedSegment:
    grant = ValidatedSegment(
        kind=kind,  # type: ignore[arg-type]
        cell=cell,
        episode_id=episode_id,
        scene_id=scene_id,
        from_version=from_version,
        to_version=to_version,
        segment=segment,
        gripper=gripper,
        state_digest=state_digest(state),
        nonce=secrets.token_hex(12),
        issued_at=time.time(),
    )
    return sign(grant, secret)


def verify(grant: ValidatedSegment, secret: bytes, ttl_s: float, now: float | None = None) -> None:
    """Raise ``TokenError`` unless ``grant.token`` is the twin's HMAC of ``grant`` and is fresh."""
    expected = hmac.new(secret, _canonical(grant), hashlib.sha256).hexdigest()
    if not grant.token or not hmac.compare_digest(expected, grant.token):
        raise TokenError(
            f"validation token for episode {grant.episode_id} v{grant.from_version}->v{grant.to_version} does not verify"
        )
    age = (time.time() if now is None else now) - grant.issued_at
    if age > ttl_s or age < -5.0:
        raise TokenError(f"validation token is {age:.0f} s old (limit {ttl_s:.0f} s)")
