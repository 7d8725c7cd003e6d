"""The retry policy of the official openai-python SDK, as pure functions (``docs/vlm-apis.md``).

- retried: 408, 409, 429, every 5xx, connect errors and timeouts; never 400, 401, 403, 422 (an answer that will
  not change); other statuses are not retried either;
- a response header ``x-should-retry: true|false`` overrides the status rule (but never makes the four above
  retryable: an auth failure does not heal by waiting);
- the wait honours ``retry-after-ms``, then ``retry-after`` (seconds or an HTTP date) when it is within
  (0, 120] s; otherwise ``min(0.5 * 2**n, 8) * U(0.75, 1)`` after the n-th failure (n = 0, 1, ...);
- a wait that would pass the caller's deadline is not taken (the caller gives up with the last error).
"""

from __future__ import annotations

import email.utils
import math
import random
import time
from collections.abc import Mapping

RETRY_STATUSES = frozenset({408, 409, 429})
NEVER_RETRY = frozenset({400, 401, 403, 422})
INITIAL_DELAY_S = 0.5
MAX_DELAY_S = 8.0
MAX_RETRY_AFTER_S = 120.0


def _header(headers: Mapping[str, str] | None, name: str) -> str | None:
    if headers is None:
        return None
    value = headers.get(name)
    if value is None:  # plain dicts in tests: match case-insensitively like httpx.Headers does
        for key, item in headers.items():
            if key.lower() == name:
                return item
    return value


def should_retry(status: int, headers: Mapping[str, str] | None = None) -> bool:
    if status in NEVER_RETRY:
        return False
    override = (_header(headers, "x-should-retry") or "").strip().lower()
    if override == "true":
        return True
    if override == "false":
        return False
    return status in RETRY_STATUSES or status >= 500


def retry_after(headers: Mapping[str, str] | None, now: float | None = None) -> float | None:
    """The server's requested wait in seconds (``retry-after-ms``, then ``retry-after``), or None."""
    raw_ms = _header(headers, "retry-after-ms")
    if raw_ms is not None:
        try:
            value = float(raw_ms) / 1000.0
            if math.isfinite(value):
                return value
        except ValueError:
            pass
    raw = _header(headers, "retry-after")
    if raw is None:
        return None
    try:
        value = float(raw)
        return value if math.isfinite(value) else None
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(raw)
    except (TypeError, ValueError):
        return None
    if when is None:
        return None
    return when.timestamp() - (time.time() if now is None else now)


def retry_delay(
    failures: int, headers: Mapping[str, str] | None = None, rng: random.Random | None = None
) -> float:
    """Seconds to wait before the next attempt after ``failures`` failed ones (1 for the first retry)."""
    asked = retry_after(headers)
    if asked is not None and 0 < asked <= MAX_RETRY_AFTER_S:
        return asked
    n = max(0, failures - 1)
    base = min(INITIAL_DELAY_S * 2.0**n, MAX_DELAY_S)
    jitter = 1.0 - 0.25 * (rng.random() if rng is not None else random.random())
    return base * jitter
