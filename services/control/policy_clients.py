"""Clients of the VLA policy servers their authors publish, speaking each wire protocol directly.

openpi (pi0, pi0-FAST, pi0.5; ``scripts/serve_policy.py``): a websocket. On connect the server sends one binary
msgpack frame, its metadata; then every binary frame the client sends is an observation dict and the answer is a
dict holding ``"actions"`` of shape (H, D). Arrays travel as maps ``{b"__ndarray__": True, b"data": <raw bytes>,
b"dtype": <numpy dtype str>, b"shape": <list>}`` (numpy scalars as ``{b"__npgeneric__": True, b"data", b"dtype"}``),
the encoding of ``openpi_client.msgpack_numpy``; a text frame is the server's traceback: an error. An API key goes
in ``Authorization: Api-Key <key>``. ``openpi-client`` itself pins numpy < 2, which this stack cannot take, so the
protocol is spoken here with ``websockets`` and ``msgpack``; ``tests/data/policy_frames`` holds frames made by
``openpi_client.msgpack_numpy`` and the tests check these bytes are the same.

OpenVLA and OpenVLA-OFT (``vla-scripts/deploy.py``): ``POST /act`` with a JSON body in which arrays are
json-numpy objects ``{"__numpy__": <base64 of the raw bytes>, "dtype": <dtype str>, "shape": [...]}``: OpenVLA takes
``image``, ``instruction`` and ``unnorm_key`` and answers one action (D,); OFT takes ``full_image`` (and wrist
images, ``state``) and answers a list of actions. The servers answer the JSON string ``"error"`` when inference
raised; an answer that is a JSON string holding json-numpy text is their "double-encoded" form.

Both clients return the chunk as a validated (H, D) float64 array or raise ``PolicyError`` naming what was wrong:
a server error, nothing within the deadline, NaN or infinity, the wrong shape.
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
from typing import Any, Protocol

import httpx
import msgpack
import numpy as np
import websockets
from websockets.asyncio.client import ClientConnection, connect

from shared.errors import ConfigError, PolicyError
from shared.logging import redact, register_secret
from shared.settings.control import PolicyConfig

# numpy dtype kinds that carry Python objects or raw records: never built from a peer's bytes (that is pickle's
# territory); a server that sends them gets a clear error instead.
_REFUSED_KINDS = ("O", "V", "c")


# ------------------------------------------------------------------------------------------- msgpack-numpy
def _pack_default(value: Any) -> Any:
    if isinstance(value, np.ndarray | np.generic) and value.dtype.kind in _REFUSED_KINDS:
        raise PolicyError(f"cannot send a numpy array of dtype {value.dtype} to a policy server")
    if isinstance(value, np.ndarray):
        # The key order is the wire format's: the same dict order packs to the same bytes as openpi_client.
        return {
            b"__ndarray__": True,
            b"data": value.tobytes(),
            b"dtype": value.dtype.str,
            b"shape": value.shape,
        }
    if isinstance(value, np.generic):
        return {b"__npgeneric__": True, b"data": value.item(), b"dtype": value.dtype.str}
    raise TypeError(f"cannot encode {type(value).__name__} for a policy server")


def _unpack_hook(value: dict[Any, Any]) -> Any:
    if b"__ndarray__" in value:
        dtype = _peer_dtype(value[b"dtype"])
        return np.frombuffer(value[b"data"], dtype=dtype).reshape(value[b"shape"])
    if b"__npgeneric__" in value:
        return _peer_dtype(value[b"dtype"]).type(value[b"data"])
    return value


def _peer_dtype(text: Any) -> np.dtype:
    try:
        dtype = np.dtype(text)
    except TypeError as exc:
        raise PolicyError(f"the server sent an array of unknown dtype {text!r}: {exc}") from None
    if dtype.kind in _REFUSED_KINDS:
        raise PolicyError(f"the server sent an array of dtype {dtype} (object/void arrays are refused)")
    return dtype


def pack_msgpack(value: Any) -> bytes:
    """Bytes of one frame, as ``openpi_client.msgpack_numpy.packb`` makes them."""
    return msgpack.packb(value, default=_pack_default)


def unpack_msgpack(data: bytes) -> Any:
    """One frame's value, as ``openpi_client.msgpack_numpy.unpackb`` reads it (arrays are read-only views)."""
    try:
        return msgpack.unpackb(data, object_hook=_unpack_hook)
    except PolicyError:
        raise
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise PolicyError(f"the server sent a frame that is not msgpack-numpy: {exc}") from None


# ---------------------------------------------------------------------------------------------- json-numpy
def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray | np.generic):
        if value.dtype.kind in _REFUSED_KINDS:
            raise PolicyError(f"cannot send a numpy array of dtype {value.dtype} to a policy server")
        array = np.ascontiguousarray(value)
        return {
            "__numpy__": base64.b64encode(array.tobytes()).decode("ascii"),
            "dtype": array.dtype.str,
            "shape": list(array.shape),
        }
    raise TypeError(f"cannot encode {type(value).__name__} for a policy server")


def _json_hook(value: dict[str, Any]) -> Any:
    if "__numpy__" in value:
        dtype = _peer_dtype(value.get("dtype"))
        array = np.frombuffer(base64.b64decode(value["__numpy__"]), dtype=dtype)
        shape = value.get("shape")
        return (
            array.reshape(shape) if shape else array[0]
        )  # an empty shape is a scalar, as json-numpy writes it
    return value


def dumps_json_numpy(value: Any) -> str:
    """JSON text with numpy arrays as json-numpy objects (what ``json_numpy.dumps`` writes)."""
    return json.dumps(value, default=_json_default)


def loads_json_numpy(text: str | bytes) -> Any:
    try:
        return json.loads(text, object_hook=_json_hook)
    except PolicyError:
        raise
    except (ValueError, TypeError) as exc:
        raise PolicyError(f"the server's answer is not json-numpy: {exc}") from None


# -------------------------------------------------------------------------------------------- the chunk
def validate_chunk(actions: Any, spec: PolicyConfig) -> np.ndarray:
    """The actions as an (H, D) float64 array, or ``PolicyError`` saying how they are unusable."""
    if isinstance(actions, list) and actions and all(isinstance(a, np.ndarray) for a in actions):
        shapes = {a.shape for a in actions}
        if len(shapes) != 1:
            raise PolicyError(
                f"policy {spec.name}: the chunk's actions have different shapes {sorted(shapes)}"
            )
        actions = np.stack(actions)
    if not isinstance(actions, np.ndarray):
        raise PolicyError(f"policy {spec.name}: the actions are a {type(actions).__name__}, not an array")
    if actions.dtype.kind not in "fiub":
        raise PolicyError(f"policy {spec.name}: the actions are of dtype {actions.dtype}, not numbers")
    if actions.ndim == 1:
        actions = actions[None, :]
    if actions.ndim != 2 or actions.shape[0] < 1:
        raise PolicyError(
            f"policy {spec.name}: actions of shape {actions.shape}, expected (H, D) with H >= 1"
        )
    width = actions.shape[1]
    if spec.action_dim is not None and width != spec.action_dim:
        raise PolicyError(
            f"policy {spec.name}: actions of shape {actions.shape}, expected D = {spec.action_dim}"
        )
    if width < spec.min_action_dim:
        raise PolicyError(
            f"policy {spec.name}: actions of shape {actions.shape}: a {spec.action} action with gripper index "
            f"{spec.gripper_index} needs D >= {spec.min_action_dim}"
        )
    values = actions.astype(np.float64)
    bad = ~np.isfinite(values)
    if bad.any():
        row, column = (int(i) for i in np.argwhere(bad)[0])
        raise PolicyError(
            f"policy {spec.name}: action {row} of the chunk holds {values[row, column]} at dimension {column}"
        )
    return values


# ------------------------------------------------------------------------------------------------ clients
class PolicyClient(Protocol):
    spec: PolicyConfig
    metadata: dict[str, Any]

    async def infer(self, observation: dict[str, Any]) -> np.ndarray: ...

    async def close(self) -> None: ...


def _api_key(spec: PolicyConfig) -> str | None:
    """The key from the environment variable ``api_key_env`` names (never from a file, never logged)."""
    if spec.api_key_env is None:
        return None
    key = os.environ.get(spec.api_key_env)
    if not key:
        raise ConfigError(
            f"policies.{spec.name}.api_key_env: the environment variable {spec.api_key_env} is not set"
        )
    register_secret(key)  # a server that echoes it in an error still never gets it into a log or the store
    return key


class OpenPIClient:
    """openpi's websocket protocol; one connection, opened on the first ``infer`` and again after a failure."""

    def __init__(self, spec: PolicyConfig) -> None:
        self.spec = spec
        self.metadata: dict[str, Any] = {}
        self._key = _api_key(spec)
        self._ws: ClientConnection | None = None

    async def _connect(self) -> ClientConnection:
        headers = {"Authorization": f"Api-Key {self._key}"} if self._key else None
        where = f"policy {self.spec.name} at {self.spec.endpoint}"
        try:
            ws = await connect(
                self.spec.endpoint,
                compression=None,
                max_size=None,
                additional_headers=headers,
                open_timeout=self.spec.timeout_s,
            )
        except (OSError, TimeoutError, websockets.InvalidHandshake, websockets.InvalidURI) as exc:
            raise PolicyError(f"{where}: cannot connect: {type(exc).__name__}: {exc}") from None
        try:
            first = await asyncio.wait_for(ws.recv(), self.spec.timeout_s)
        except TimeoutError:
            await ws.close()
            raise PolicyError(
                f"{where}: no metadata frame within {self.spec.timeout_s:g} s", code="timeout"
            ) from None
        except websockets.ConnectionClosed as exc:
            raise PolicyError(f"{where}: closed before its metadata frame: {exc}") from None
        if isinstance(first, str):
            await ws.close()
            raise PolicyError(f"{where}: the server sent an error instead of its metadata: {first[-2000:]}")
        metadata = unpack_msgpack(first)
        self.metadata = metadata if isinstance(metadata, dict) else {"metadata": metadata}
        return ws

    async def infer(self, observation: dict[str, Any]) -> np.ndarray:
        where = f"policy {self.spec.name} at {self.spec.endpoint}"
        if self._ws is None:
            self._ws = await self._connect()
        ws = self._ws
        try:
            await ws.send(pack_msgpack(observation))
            answer = await asyncio.wait_for(ws.recv(), self.spec.timeout_s)
        except TimeoutError:
            # A late answer would be read as the next observation's: the connection is spent.
            await self._drop()
            raise PolicyError(
                f"{where}: no actions within {self.spec.timeout_s:g} s", code="timeout"
            ) from None
        except websockets.ConnectionClosed as exc:
            self._ws = None
            raise PolicyError(f"{where}: the connection closed: {exc}") from None
        if isinstance(answer, str):  # the server's traceback; it closes the connection after it
            await self._drop()
            raise PolicyError(f"{where}: server error: {redact(answer.strip()[-2000:])}")
        reply = unpack_msgpack(answer)
        if not isinstance(reply, dict) or "actions" not in reply:
            keys = sorted(map(str, reply)) if isinstance(reply, dict) else type(reply).__name__
            raise PolicyError(f"{where}: the answer has no 'actions' (got {keys})")
        return validate_chunk(reply["actions"], self.spec)

    async def _drop(self) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            await ws.close()

    async def close(self) -> None:
        await self._drop()


class OpenVLAClient:
    """OpenVLA's and OpenVLA-OFT's ``POST /act``: one JSON request per query."""

    def __init__(self, spec: PolicyConfig) -> None:
        self.spec = spec
        self.metadata: dict[str, Any] = {}
        key = _api_key(spec)
        headers = {"content-type": "application/json"} | ({"authorization": f"Bearer {key}"} if key else {})
        self._http = httpx.AsyncClient(timeout=spec.timeout_s, headers=headers)

    async def infer(self, observation: dict[str, Any]) -> np.ndarray:
        where = f"policy {self.spec.name} at {self.spec.endpoint}"
        body = dict(observation)
        if self.spec.unnorm_key is not None:
            body["unnorm_key"] = self.spec.unnorm_key
        try:
            response = await asyncio.wait_for(
                self._http.post(self.spec.endpoint, content=dumps_json_numpy(body).encode()),
                self.spec.timeout_s,
            )
        except (TimeoutError, httpx.TimeoutException):
            raise PolicyError(
                f"{where}: no actions within {self.spec.timeout_s:g} s", code="timeout"
            ) from None
        except httpx.HTTPError as exc:
            raise PolicyError(f"{where}: {type(exc).__name__}: {exc}") from None
        if response.status_code != 200:
            raise PolicyError(f"{where}: HTTP {response.status_code}: {redact(response.text[:500])}")
        answer = loads_json_numpy(response.content)
        if isinstance(answer, str):
            if answer.strip() == "error":
                raise PolicyError(f"{where}: server error: it answered 'error' (its log has the traceback)")
            answer = loads_json_numpy(answer)  # the double-encoded form
        return validate_chunk(answer, self.spec)

    async def close(self) -> None:
        await self._http.aclose()


def policy_client(spec: PolicyConfig) -> PolicyClient:
    if spec.provider == "openpi":
        return OpenPIClient(spec)
    return OpenVLAClient(spec)
