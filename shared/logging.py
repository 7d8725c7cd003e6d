"""Logging setup shared by every entry point, with redaction of registered secrets.

Secrets (API keys, the token secret, the REST bearer token) are registered with ``register_secret`` when they are
read from the environment; every log record is scrubbed of them before it is formatted, so a secret that ends up in
an exception message or a provider's error body still never reaches a log.
"""

from __future__ import annotations

import logging
import sys

_SECRETS: set[str] = set()


def register_secret(value: str | None) -> None:
    if value and len(value) >= 4:
        _SECRETS.add(value)


def redact(text: str) -> str:
    for secret in _SECRETS:
        if secret in text:
            text = text.replace(secret, "***")
    return text


class _RedactingFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return redact(super().format(record))


def setup_logging(level: str = "info", prefix: str = "ag") -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(
        _RedactingFormatter(f"%(asctime)s %(levelname).1s {prefix} %(name)s: %(message)s", "%H:%M:%S")
    )
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    # Third-party chatter at info level drowns the planning log.
    for noisy in ("httpx", "httpcore", "uvicorn.access", "zenoh"):
        logging.getLogger(noisy).setLevel(max(logging.WARNING, root.level))
