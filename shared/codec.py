"""The one wire codec: typed pydantic messages as msgpack, never pickle.

Every payload is a msgpack map ``{"type": <message class name>, "schema": <int>, "body": {...}}``. Decoding checks
the type name against the type expected on the key, the schema version, and validates the body with pydantic, so a
bad payload becomes one ``MessageError`` naming the field and what was expected. numpy arrays travel as msgpack
extension 1 (dtype, shape, raw little-endian bytes); images travel as already-encoded PNG/JPEG ``bytes``.

    >>> from shared.messages import HealthRequest
    >>> decode(encode(HealthRequest()), HealthRequest)
    HealthRequest()
"""

from __future__ import annotations

from typing import Annotated, Any, TypeVar

import msgpack
import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    PlainSerializer,
    PlainValidator,
    SerializationInfo,
    ValidationError,
    WithJsonSchema,
)

from shared.errors import MessageError

SCHEMA_VERSION = 1
_NDARRAY_EXT = 1
# Arrays on the wire are plain numeric data; object/void dtypes would be a way to smuggle anything else.
_ALLOWED_DTYPES = {"<f8", "<f4", "<i8", "<i4", "|u1", "|b1", "<u2", "<i2"}


class Message(BaseModel):
    """Base of every message on a Zenoh key. Unknown fields are errors, not silently dropped."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True, ser_json_bytes="base64")


M = TypeVar("M", bound=Message)


def _to_array(value: Any) -> np.ndarray:
    if isinstance(value, np.ndarray):
        array = value
    elif isinstance(value, list | tuple):
        try:
            array = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"expected a numeric array, got {type(value).__name__} ({exc})") from None
    else:
        raise ValueError(f"expected a numeric array, got {type(value).__name__}")
    if array.dtype.kind not in "fiub":
        raise ValueError(f"expected a numeric array, got dtype {array.dtype}")
    if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
        raise ValueError("array contains NaN or infinity")
    return array


def _array_out(array: np.ndarray, info: SerializationInfo) -> Any:
    return array.tolist() if info.mode == "json" else array


NDArray = Annotated[
    np.ndarray,
    PlainValidator(_to_array),
    PlainSerializer(_array_out),
    WithJsonSchema({"type": "array", "items": {}}),
]


def shaped(array: np.ndarray, columns: int, name: str) -> np.ndarray:
    """Check that ``array`` is (n, columns) float; used by message validators for waypoints and quaternions."""
    if array.ndim != 2 or array.shape[1] != columns:
        raise ValueError(f"{name}: expected shape (n, {columns}), got {array.shape}")
    return array.astype(np.float64, copy=False)


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        array = np.ascontiguousarray(obj)
        dtype = array.dtype.newbyteorder("<") if array.dtype.byteorder == ">" else array.dtype
        array = array.astype(dtype, copy=False)
        header = msgpack.packb([dtype.str, list(array.shape)])
        return msgpack.ExtType(_NDARRAY_EXT, header + array.tobytes())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _ext_hook(code: int, data: bytes) -> Any:
    if code != _NDARRAY_EXT:
        raise MessageError(f"unknown msgpack extension type {code}")
    unpacker = msgpack.Unpacker(raw=False)
    unpacker.feed(data)
    dtype_str, shape = unpacker.unpack()
    offset = unpacker.tell()
    if dtype_str not in _ALLOWED_DTYPES:
        raise MessageError(f"array dtype {dtype_str!r} is not allowed on the wire")
    dtype = np.dtype(dtype_str)
    count = int(np.prod(shape)) if shape else 1
    raw = data[offset:]
    if len(raw) != count * dtype.itemsize:
        raise MessageError(
            f"array of shape {shape} and dtype {dtype_str} needs {count * dtype.itemsize} bytes"
        )
    return np.frombuffer(raw, dtype=dtype).reshape(shape).copy()


def encode(message: Message) -> bytes:
    body = message.model_dump(mode="python")
    return msgpack.packb(
        {"type": type(message).__name__, "schema": SCHEMA_VERSION, "body": body},
        default=_pack_default,
        use_bin_type=True,
    )


def format_validation_error(model_name: str, error: ValidationError) -> str:
    parts = []
    for item in error.errors()[:5]:
        where = ".".join(str(p) for p in item["loc"]) or "(body)"
        parts.append(f"{model_name}.{where}: {item['msg']}")
    more = len(error.errors()) - 5
    if more > 0:
        parts.append(f"... and {more} more")
    return "; ".join(parts)


def decode(payload: bytes, expected: type[M]) -> M:
    """Decode ``payload`` as ``expected`` or raise ``MessageError`` saying what was wrong."""
    try:
        envelope = msgpack.unpackb(payload, ext_hook=_ext_hook, raw=False, strict_map_key=True)
    except MessageError:
        raise
    except Exception as exc:
        raise MessageError(f"payload is not msgpack ({type(exc).__name__}: {exc})") from None
    if not isinstance(envelope, dict) or set(envelope) != {"type", "schema", "body"}:
        raise MessageError("payload is not a message envelope: expected a map with type, schema and body")
    if envelope["type"] != expected.__name__:
        raise MessageError(f"expected a {expected.__name__} message, got {envelope['type']!r}")
    if envelope["schema"] != SCHEMA_VERSION:
        raise MessageError(
            f"{expected.__name__}: schema version {envelope['schema']!r} is not supported (expected {SCHEMA_VERSION})"
        )
    if not isinstance(envelope["body"], dict):
        raise MessageError(f"{expected.__name__}: body must be a map")
    try:
        return expected.model_validate(envelope["body"])
    except ValidationError as exc:
        raise MessageError(format_validation_error(expected.__name__, exc)) from None
