"""``GET /episodes/{id}``'s body, encoded once per change of what it shows.

Dashboards poll the episode resource far more often than a running episode changes (a step takes seconds; 50
clients poll back to back), so the control service keeps each episode's encoded summary and serves those bytes
until the episode changes. "Changes" is decided by comparing what the summary is made of, never by a timer: a
running episode's record is mutated in place by its loop (a step's outcome after it executed, the totals after a
step joined), so its fingerprint is the values of the record's fields and of its last step's summary fields, kept
as a deep copy; a stored episode's is the store's count of writes to it (this service is the store's only writer).

    cache = OverviewCache()
    body = cache.get(record.id, fingerprint, lambda: EpisodeOverview.of(record, steps, last))
"""

from __future__ import annotations

import copy
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

from services.control.records import EpisodeOverview, EpisodeRecord, StepSummary

# The record's fields that the summary shows: all but the steps (counted and summarised) and the scene (left out).
RECORD_FIELDS = tuple(f for f in EpisodeRecord.model_fields if f not in ("steps", "scene"))


def running_fingerprint(record: EpisodeRecord) -> tuple[Any, ...]:
    """What a running episode's summary is made of, read from the live record (a few microseconds)."""
    last = StepSummary.fields_of(record.steps[-1]) if record.steps else None
    return (tuple(getattr(record, f) for f in RECORD_FIELDS), len(record.steps), last)


class OverviewCache:
    """The newest encoded summary of the ``size`` most recently read episodes."""

    def __init__(self, size: int = 256) -> None:
        self.size = size
        self._entries: OrderedDict[str, tuple[Any, bytes]] = OrderedDict()
        self.builds = 0  # how many summaries were encoded: what the cache saved is visible in tests

    def get(
        self, episode_id: str, fingerprint: Any, build: Callable[[], EpisodeOverview | None]
    ) -> bytes | None:
        """The cached body while ``fingerprint`` is unchanged, else ``build()``'s, encoded (None: no such episode,
        nothing cached)."""
        entry = self._entries.get(episode_id)
        if entry is not None and entry[0] == fingerprint:
            self._entries.move_to_end(episode_id)
            return entry[1]
        overview = build()
        if overview is None:
            return None
        body = overview.model_dump_json().encode()
        self.builds += 1
        # A deep copy: the live record's lists and dicts change in place, and a fingerprint holding them would
        # change with them and never differ.
        self._entries[episode_id] = (copy.deepcopy(fingerprint), body)
        self._entries.move_to_end(episode_id)
        while len(self._entries) > self.size:
            self._entries.popitem(last=False)
        return body
