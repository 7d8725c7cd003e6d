"""``GET /episodes/{id}``'s cached body (services/control/overview.py): encoded once per change of what it shows,
and never stale: a running episode's loop changes its record and its last step in place, a stored episode changes
through the store; and the API's socket sends without Nagle's delays. Real records, a real SQLite store, real
sockets; the whole API under load is ``ag bench api``."""

from __future__ import annotations

import asyncio
import json
import socket
import time

import pytest

from services.control.overview import OverviewCache, running_fingerprint
from services.control.records import EpisodeOverview, EpisodeRecord, StepRecord
from services.control.service import listening_socket
from services.control.store import EpisodeStore
from shared.errors import ConfigError


def _record() -> EpisodeRecord:
    return EpisodeRecord(
        id="summary0test",
        task="sponge_stacking",
        instruction="stack the sponges",
        seed=2,
        variant="full",
        evaluators=["oracle"],
        backend="sim",
        status="running",
        created_at=time.time(),
    )


def _step(index: int) -> StepRecord:
    return StepRecord(
        index=index, stage=0, stage_name="grasp", stage_step=index, count=8, radius=0.1, theta_deg=30.0,
        version=index, feasible=3, chosen=1, signals={"gripper": "open"}, outcome="validated T1, executing",
    )  # fmt: skip


def _served(cache: OverviewCache, record: EpisodeRecord) -> dict:
    body = cache.get(
        record.id,
        running_fingerprint(record),
        lambda: EpisodeOverview.of(record, len(record.steps), record.steps[-1] if record.steps else None),
    )
    assert body is not None
    return json.loads(body)


def test_a_running_episode_is_encoded_once_per_change_and_never_served_stale():
    cache, record = OverviewCache(), _record()
    first = _served(cache, record)
    assert first["steps"] == 0 and first["last_step"] is None and cache.builds == 1
    assert (
        _served(cache, record) == first and cache.builds == 1
    )  # unchanged: the same bytes, not encoded again

    record.steps.append(_step(0))
    record.vlm_calls += 9
    served = _served(cache, record)
    assert served["steps"] == 1 and served["vlm_calls"] == 9 and cache.builds == 2
    assert served["last_step"]["outcome"] == "validated T1, executing"

    # The loop finishes a step's record in place after it joined the episode (plan-ahead: after it executed).
    record.steps[-1].outcome = "moved"
    record.steps[-1].timings_ms["total_ms"] = 812.0
    record.steps[-1].signals["gripper"] = "closed"
    served = _served(cache, record)
    last = served["last_step"]
    assert (last["outcome"], last["total_ms"], last["signals"]) == ("moved", 812.0, {"gripper": "closed"})

    record.stage = 1
    assert _served(cache, record)["stage"] == 1
    record.status, record.reason = "completed", "the twin judged the task done"
    assert _served(cache, record)["status"] == "completed"
    record.verdict = {"success": True, "note": ""}
    assert _served(cache, record)["verdict"] == {"success": True, "note": ""}
    record.verdict["note"] = "stacked"  # a dict changed in place: the fingerprint holds a copy, so it differs
    assert _served(cache, record)["verdict"]["note"] == "stacked"
    builds = cache.builds
    assert _served(cache, record)["verdict"]["note"] == "stacked" and cache.builds == builds


def test_a_stored_episode_is_encoded_again_after_each_write_and_unknown_ids_are_not_cached(tmp_path):
    store, cache = EpisodeStore(tmp_path / "episodes.sqlite"), OverviewCache()
    record = _record()
    record.status = "completed"
    store.save_episode(record)
    store.save_step(record.id, _step(0))

    def served() -> dict:
        def build() -> EpisodeOverview | None:
            head = store.head(record.id)
            return (
                None
                if head is None
                else EpisodeOverview.of(head, store.step_count(record.id), store.last_step(record.id))
            )

        body = cache.get(record.id, ("stored", store.writes(record.id)), build)
        assert body is not None
        return json.loads(body)

    assert served()["status"] == "completed" and served()["steps"] == 1 and cache.builds == 1
    record.status = "succeeded"
    store.save_episode(record)
    assert served()["status"] == "succeeded" and cache.builds == 2
    assert cache.get("nosuchepisode", ("stored", 0), lambda: None) is None
    assert cache.get("nosuchepisode", ("stored", 0), lambda: None) is None and cache.builds == 2
    store.close()


def test_the_cache_keeps_the_most_recently_read_episodes():
    cache = OverviewCache(size=2)
    records = [_record().model_copy(update={"id": f"episode{k}"}) for k in range(3)]
    for record in records:
        _served(cache, record)
    _served(cache, records[2])
    assert cache.builds == 3
    _served(cache, records[0])  # the oldest was let go
    assert cache.builds == 4


async def test_the_api_socket_answers_without_nagle_delays():
    # asyncio turns Nagle off only on a socket whose protocol says TCP; uvicorn sends a response's head and body
    # apart, so with Nagle on each body waited ~40 ms for the client's delayed ACK (services/control/README.md, "Under load").
    sock = listening_socket("127.0.0.1", 0)
    accepted: asyncio.Queue[asyncio.Transport] = asyncio.Queue()

    class Accept(asyncio.Protocol):
        def connection_made(self, transport: asyncio.BaseTransport) -> None:
            accepted.put_nowait(transport)  # type: ignore[arg-type]

    server = await asyncio.get_running_loop().create_server(Accept, sock=sock)
    try:
        _, writer = await asyncio.open_connection(*sock.getsockname())
        transport = await asyncio.wait_for(accepted.get(), 5)
        served = transport.get_extra_info("socket")
        assert served.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1
        writer.close()
        transport.close()
    finally:
        server.close()
        await server.wait_closed()


def test_a_port_in_use_is_a_config_error_naming_it():
    sock = listening_socket("127.0.0.1", 0)
    port = sock.getsockname()[1]
    sock.listen()
    try:
        with pytest.raises(ConfigError, match=f"cannot listen on 127.0.0.1:{port}"):
            listening_socket("127.0.0.1", port)
    finally:
        sock.close()
