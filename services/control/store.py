"""The episode store: SQLite in WAL mode, images as content-addressed files beside it.

A step is committed before its segment is sent to the executor, so a crash never loses a step that moved the robot.
When the control service opens it, episodes still marked ``running`` (their control process died) become
``interrupted`` with their steps intact; a tool that only reads (``EpisodeStore.existing``) changes nothing, so it
can read the store of a running system. Nothing secret is stored: records hold the names of evaluators, never
their keys.

    with EpisodeStore.existing(Path("var/episodes.sqlite")) as store:
        record = store.require("948fceeb63a1")
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
import time
from collections import defaultdict
from pathlib import Path

from services.control.records import EpisodeRecord, StepRecord
from shared.errors import NotFoundError
from shared.messages import EpisodeEvent

SCHEMA = """
CREATE TABLE IF NOT EXISTS episodes (
    id TEXT PRIMARY KEY,
    task TEXT NOT NULL,
    status TEXT NOT NULL,
    created_at REAL NOT NULL,
    record TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS steps (
    episode_id TEXT NOT NULL REFERENCES episodes(id),
    idx INTEGER NOT NULL,
    record TEXT NOT NULL,
    PRIMARY KEY (episode_id, idx)
);
CREATE TABLE IF NOT EXISTS events (
    episode_id TEXT NOT NULL REFERENCES episodes(id),
    seq INTEGER NOT NULL,
    event TEXT NOT NULL,
    PRIMARY KEY (episode_id, seq)
);
CREATE INDEX IF NOT EXISTS episodes_status ON episodes(status, created_at);
"""


class EpisodeStore:
    def __init__(self, path: Path, *, recover: bool = True) -> None:
        """Open (or create) the store at ``path``; ``recover`` marks episodes left running as interrupted."""
        self.path = path
        self.images = path.parent / f"{path.stem}-images"
        path.parent.mkdir(parents=True, exist_ok=True)
        self.images.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        # Writes to each episode (its record or a step) through this store object: a cached summary of a stored
        # episode is current while this count is unchanged (the control service is the store's only writer).
        self._writes: dict[str, int] = defaultdict(int)
        self._db = sqlite3.connect(str(path), check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(SCHEMA)
        self.interrupted = self._mark_interrupted() if recover else []

    @classmethod
    def existing(cls, path: Path) -> EpisodeStore:
        """A store that must exist already, opened for reading: nothing is recovered or created."""
        if not path.is_file():
            raise NotFoundError(f"no episode store at {path}")
        return cls(path, recover=False)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> EpisodeStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _mark_interrupted(self) -> list[str]:
        with self._lock:
            rows = self._db.execute(
                "SELECT id, record FROM episodes WHERE status IN ('running', 'pending')"
            ).fetchall()
            for episode_id, raw in rows:
                record = EpisodeRecord.model_validate_json(raw)
                record.status = "interrupted"
                record.reason = "the control service stopped while the episode was running"
                record.finished_at = time.time()
                self._db.execute(
                    "UPDATE episodes SET status = ?, record = ? WHERE id = ?",
                    (record.status, record.model_dump_json(exclude={"steps"}), episode_id),
                )
        return [row[0] for row in rows]

    # ------------------------------------------------------------------------------------------- writes
    def writes(self, episode_id: str) -> int:
        return self._writes.get(episode_id, 0)

    def save_episode(self, record: EpisodeRecord) -> None:
        with self._lock:
            self._writes[record.id] += 1
            self._db.execute(
                "INSERT INTO episodes (id, task, status, created_at, record) VALUES (?, ?, ?, ?, ?) "
                "ON CONFLICT(id) DO UPDATE SET status = excluded.status, record = excluded.record",
                (
                    record.id,
                    record.task,
                    record.status,
                    record.created_at,
                    record.model_dump_json(exclude={"steps"}),
                ),
            )

    def save_step(self, episode_id: str, step: StepRecord) -> None:
        with self._lock:
            self._writes[episode_id] += 1
            self._db.execute(
                "INSERT INTO steps (episode_id, idx, record) VALUES (?, ?, ?) "
                "ON CONFLICT(episode_id, idx) DO UPDATE SET record = excluded.record",
                (episode_id, step.index, step.model_dump_json()),
            )

    def save_event(self, event: EpisodeEvent) -> None:
        with self._lock:
            self._db.execute(
                "INSERT OR REPLACE INTO events (episode_id, seq, event) VALUES (?, ?, ?)",
                (event.episode_id, event.seq, event.model_dump_json()),
            )

    def events(self, episode_id: str, after: int = 0) -> list[EpisodeEvent]:
        with self._lock:
            rows = self._db.execute(
                "SELECT event FROM events WHERE episode_id = ? AND seq > ? ORDER BY seq", (episode_id, after)
            ).fetchall()
        return [EpisodeEvent.model_validate_json(r[0]) for r in rows]

    def put_image(self, data: bytes, suffix: str = ".png") -> str:
        name = hashlib.sha256(data).hexdigest()[:32] + suffix
        target = self.images / name
        if not target.exists():
            tmp = target.with_suffix(".tmp")
            tmp.write_bytes(data)
            tmp.replace(target)
        return name

    # -------------------------------------------------------------------------------------------- reads
    def get(self, episode_id: str) -> EpisodeRecord | None:
        with self._lock:
            row = self._db.execute("SELECT record FROM episodes WHERE id = ?", (episode_id,)).fetchone()
            if row is None:
                return None
            steps = self._db.execute(
                "SELECT record FROM steps WHERE episode_id = ? ORDER BY idx", (episode_id,)
            ).fetchall()
        record = EpisodeRecord.model_validate_json(row[0])
        record.steps = [StepRecord.model_validate_json(s[0]) for s in steps]
        return record

    def head(self, episode_id: str) -> EpisodeRecord | None:
        """The episode's record without its steps (cheap: no step is read)."""
        with self._lock:
            row = self._db.execute("SELECT record FROM episodes WHERE id = ?", (episode_id,)).fetchone()
        return None if row is None else EpisodeRecord.model_validate_json(row[0])

    def step_count(self, episode_id: str) -> int:
        with self._lock:
            (count,) = self._db.execute(
                "SELECT count(*) FROM steps WHERE episode_id = ?", (episode_id,)
            ).fetchone()
        return int(count)

    def step_counts(self, episode_ids: list[str]) -> dict[str, int]:
        if not episode_ids:
            return {}
        marks = ",".join("?" * len(episode_ids))
        with self._lock:
            rows = self._db.execute(
                f"SELECT episode_id, count(*) FROM steps WHERE episode_id IN ({marks}) GROUP BY episode_id",
                episode_ids,
            ).fetchall()
        return {episode_id: int(count) for episode_id, count in rows}

    def step(self, episode_id: str, index: int) -> StepRecord | None:
        with self._lock:
            row = self._db.execute(
                "SELECT record FROM steps WHERE episode_id = ? AND idx = ?", (episode_id, index)
            ).fetchone()
        return None if row is None else StepRecord.model_validate_json(row[0])

    def last_step(self, episode_id: str) -> StepRecord | None:
        with self._lock:
            row = self._db.execute(
                "SELECT record FROM steps WHERE episode_id = ? ORDER BY idx DESC LIMIT 1", (episode_id,)
            ).fetchone()
        return None if row is None else StepRecord.model_validate_json(row[0])

    def steps(self, episode_id: str, after: int = -1, limit: int = 100) -> list[StepRecord]:
        """The steps with an index above ``after``, in order, at most ``limit``."""
        with self._lock:
            rows = self._db.execute(
                "SELECT record FROM steps WHERE episode_id = ? AND idx > ? ORDER BY idx LIMIT ?",
                (episode_id, after, limit),
            ).fetchall()
        return [StepRecord.model_validate_json(r[0]) for r in rows]

    def require(self, episode_id: str) -> EpisodeRecord:
        """The episode, or ``NotFoundError`` naming it and the store."""
        record = self.get(episode_id)
        if record is None:
            raise NotFoundError(f"no episode {episode_id!r} in {self.path}")
        return record

    def list(
        self, status: str | None = None, task: str | None = None, limit: int = 50, offset: int = 0
    ) -> list[EpisodeRecord]:
        query, args = "SELECT record FROM episodes WHERE 1=1", []
        if status:
            query += " AND status = ?"
            args.append(status)
        if task:
            query += " AND task = ?"
            args.append(task)
        query += " ORDER BY created_at DESC LIMIT ? OFFSET ?"
        args += [limit, offset]
        with self._lock:
            rows = self._db.execute(query, args).fetchall()
        return [EpisodeRecord.model_validate(json.loads(r[0])) for r in rows]

    def image_path(self, name: str) -> Path | None:
        if "/" in name or ".." in name:
            return None
        path = self.images / name
        return path if path.exists() else None
