"""Config loading: one TOML file, validated once at start, errors that name the file, the key and the value.

The file is chosen by ``--config FILE``, else the ``AG_CONFIG`` environment variable, else ``configs/default.toml``.
Section models live beside the service that owns them (``services/<name>/config.py``); the whole file is
validated by ``shared.settings.project.ProjectConfig`` so that a bad file stops every service, not just the one that
happens to read the bad key.
"""

from __future__ import annotations

import os
import re
import tomllib
from pathlib import Path
from typing import Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from shared.errors import ConfigError

PROJECT_ROOT = Path(__file__).resolve().parents[1]
CONFIG_ENV = "AG_CONFIG"
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/\S+$")


class ConfigModel(BaseModel):
    """Base of every config section: unknown keys are errors (a typo must not silently fall back to a default)."""

    model_config = ConfigDict(extra="forbid", validate_default=True)


T = TypeVar("T", bound=BaseModel)


def unique_names(entries: list[Any], what: str) -> list[Any]:
    """A list of named config entries whose names are unique, or the repeated names."""
    names = [entry.name for entry in entries]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValueError(f"{what} names must be unique, repeated: {duplicates}")
    return entries


class ZenohSettings(ConfigModel):
    """How a service joins the Zenoh network.

    With ``ZENOH_CONFIG`` (or ``config_file``) naming a Zenoh JSON5 file, that file is the base and only the keys
    written explicitly in this table are laid over it. ``AG_ZENOH_CONNECT`` / ``AG_ZENOH_LISTEN`` (comma-separated
    endpoints) override ``connect`` / ``listen``: that is how ``ag up`` and docker compose point services at their hub.
    """

    mode: Literal["peer", "client"] = Field(
        "peer", description="peer: mesh with other peers; client: via a router"
    )
    connect: list[str] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"], description="endpoints to dial"
    )
    listen: list[str] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:0"], description="endpoints to accept on"
    )
    multicast_scouting: bool = Field(
        False, description="UDP multicast discovery (off: endpoints are explicit)"
    )
    config_file: str | None = Field(None, description="a Zenoh JSON5 config file used as the base")
    rpc_over_shm: bool = Field(
        False, description="let queries use shared memory (off by default: zenoh #2628 drops stalled queries)"
    )
    lease_s: float | None = Field(
        None,
        ge=1.0,
        le=600.0,
        description="how long this session's peers keep it (and its liveliness tokens) without hearing from it: a "
        "frozen process's token goes after this lease; unset: Zenoh's own 10 s (docs/zenoh.md)",
    )

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, value: list[str]) -> list[str]:
        for endpoint in value:
            if not _ENDPOINT.match(endpoint):
                raise ValueError(f"{endpoint!r} is not a Zenoh endpoint like 'tcp/127.0.0.1:7447'")
        return value


def resolve_config_path(explicit: str | os.PathLike[str] | None) -> Path:
    if explicit:
        return Path(explicit)
    if os.environ.get(CONFIG_ENV):
        return Path(os.environ[CONFIG_ENV])
    local = Path.cwd() / "configs" / "default.toml"
    return local if local.exists() else PROJECT_ROOT / "configs" / "default.toml"


def read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as handle:
            return tomllib.load(handle)
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None


def describe_validation_error(source: str, error: ValidationError, raw: Any = None) -> str:
    lines = []
    for item in error.errors():
        location = ".".join(str(part) for part in item["loc"])
        message = item["msg"]
        if item["type"] == "extra_forbidden":
            message = "unknown key"
        got = item.get("input")
        shown = (
            ""
            if item["type"] in ("missing", "extra_forbidden") or isinstance(got, dict)
            else f" (got {got!r})"
        )
        lines.append(f"{source}: {location or '(top level)'}: {message}{shown}")
    return "\n".join(lines)


def validate(model: type[T], data: Any, source: str) -> T:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(describe_validation_error(source, exc)) from None


def apply_overrides(data: dict[str, Any], overrides: list[str], source: str) -> dict[str, Any]:
    """Lay ``dotted.key=value`` overrides over the raw file; the value is TOML (``8081``, ``"sim"``, ``[1, 2]``)."""
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"override {item!r}: expected dotted.key=value")
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw.strip()  # a bare word is a string
        node = data
        parts = key.strip().split(".")
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"{source}: override {key}: {part} is not a table")
            node = child
        node[parts[-1]] = value
    return data


EXTENDS_KEY = "extends"


def merge_tables(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` laid on ``base``: tables merge key by key, everything else (values, arrays of tables) replaces."""
    merged = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merge_tables(merged[key], value)
        else:
            merged[key] = value
    return merged


def read_config(path: Path, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """A config file, with ``extends = "other.toml"`` (relative to the file) laid over the file it names.

    A preset (``configs/paper.toml``, ``configs/study.toml``) states only what it changes, so it cannot drift from
    the defaults it shares. Arrays of tables (``[[evaluators]]``) are replaced as a whole, never merged.
    """
    data = read_toml(path)
    parent = data.pop(EXTENDS_KEY, None)
    if parent is None:
        return data
    if not isinstance(parent, str) or not parent:
        raise ConfigError(f"{path}: {EXTENDS_KEY}: a file name is required (got {parent!r})")
    base_path = (path.parent / parent).resolve()
    if base_path in _seen or base_path == path.resolve():
        raise ConfigError(f"{path}: {EXTENDS_KEY}: {parent!r} extends itself (a cycle)")
    return merge_tables(read_config(base_path, (*_seen, path.resolve())), data)


def load(
    model: type[T], explicit: str | os.PathLike[str] | None = None, overrides: list[str] | None = None
) -> tuple[T, Path]:
    path = resolve_config_path(explicit)
    data = apply_overrides(read_config(path), overrides or [], str(path))
    return validate(model, data, str(path)), path


def resolve_path(value: str, base: Path = PROJECT_ROOT) -> Path:
    """A path from a config file: absolute, or relative to the project root (where configs/ lives)."""
    path = Path(value).expanduser()
    return path if path.is_absolute() else base / path
