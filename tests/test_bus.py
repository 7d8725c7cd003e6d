"""The Zenoh bridge over real peers (a unix socket hub per test): request/reply, errors, fan-out, liveliness."""

from __future__ import annotations

import asyncio
import signal
import sys
import time

import pytest

from shared import keys
from shared.bus import Bus
from shared.codec import encode
from shared.errors import MessageError, NoResponder, RemoteError, RequestTimeout, StaleStateError
from shared.messages import HealthReply, HealthRequest

from .conftest import answered, eventually

ENDPOINT = keys.health("twin")


def _reply(instance: str) -> HealthReply:
    return HealthReply(service="twin", instance=instance, state="running", uptime_s=0.0)


@pytest.fixture
async def peers(hub: Bus, peer):
    a = await Bus.connect(peer(), "c0")
    b = await Bus.connect(peer(), "c0")
    try:
        yield a, b
    finally:
        await a.close()
        await b.close()


async def test_request_reply_between_two_peers(peers):
    server, client = peers

    async def handle(_: HealthRequest) -> HealthReply:
        return _reply("main")

    server.serve(ENDPOINT.key("c0", "main"), ENDPOINT, handle)
    reply = await answered(client, ENDPOINT.key("c0", "main"), ENDPOINT, HealthRequest())
    assert reply == _reply("main")


async def test_handler_errors_arrive_as_remote_errors_with_their_code(peers):
    server, client = peers

    async def handle(_: HealthRequest) -> HealthReply:
        raise StaleStateError("v3 is gone")

    server.serve(ENDPOINT.key("c0", "main"), ENDPOINT, handle)
    with pytest.raises(RemoteError) as caught:  # an error reply is an answer: sent once routed
        await answered(client, ENDPOINT.key("c0", "main"), ENDPOINT, HealthRequest())
    assert caught.value.code == "stale_version"
    assert "v3 is gone" in caught.value.remote_message


async def test_a_bad_payload_is_answered_with_bad_request_and_the_server_keeps_serving(peers):
    server, client = peers

    async def handle(_: HealthRequest) -> HealthReply:
        return _reply("main")

    key = ENDPOINT.key("c0", "main")
    server.serve(key, ENDPOINT, handle)
    assert (await answered(client, key, ENDPOINT, HealthRequest())).instance == "main"  # routed
    replies = await asyncio.to_thread(
        lambda: list(client.session.get(key, payload=b"\x00garbage", timeout=2.0))
    )
    assert len(replies) == 1 and replies[0].err is not None
    assert b"bad_request" in replies[0].err.payload.to_bytes()
    assert (await client.request(key, ENDPOINT, HealthRequest(), timeout=2.0)).instance == "main"


async def test_no_responder_and_timeout_are_distinct(peers):
    server, client = peers
    with pytest.raises(NoResponder, match="no service answered"):
        await client.request(ENDPOINT.key("c0", "nobody"), ENDPOINT, HealthRequest(), timeout=0.5)

    async def slow(_: HealthRequest) -> HealthReply:
        await asyncio.sleep(2.0)  # slow on purpose: past the caller's deadline
        return _reply("slow")

    server.serve(ENDPOINT.key("c0", "slow"), ENDPOINT, slow)
    with pytest.raises(RequestTimeout):  # sent again only while nothing serves the key (NoResponder)
        await eventually(
            lambda: client.request(ENDPOINT.key("c0", "slow"), ENDPOINT, HealthRequest(), timeout=0.5),
            "the slow queryable routed",
            retry=(NoResponder,),
        )


async def test_fan_out_gets_one_reply_per_queryable(peers):
    server, client = peers
    for name in ("a", "b", "c"):

        async def handle(_: HealthRequest, name: str = name) -> HealthReply:
            return _reply(name)

        server.serve(ENDPOINT.key("c0", name), ENDPOINT, handle)
    # The last one declared answers: the two before it are routed too (one session's declarations arrive in order).
    await answered(client, ENDPOINT.key("c0", "c"), ENDPOINT, HealthRequest())
    outcomes = await client.request_all("ag/c0/twin/*/health", ENDPOINT, HealthRequest(), timeout=2.0)
    assert sorted(o.value.instance for o in outcomes) == ["a", "b", "c"]
    assert sorted(keys.instance_of(o.key) for o in outcomes) == ["a", "b", "c"]


async def test_a_reply_of_the_wrong_type_is_an_error_not_a_crash(peers):
    server, client = peers
    key = ENDPOINT.key("c0", "liar")

    def on_query(query):
        with query:
            query.reply(key, encode(HealthRequest()))

    server._entities.append(server.session.declare_queryable(key, on_query))
    with pytest.raises(MessageError, match="expected a HealthReply"):
        await answered(client, key, ENDPOINT, HealthRequest())


async def test_liveliness_tokens_come_and_go(peers):
    server, client = peers
    seen: list[tuple[str, str, bool]] = []
    client.watch_alive("render", lambda s, i, alive: seen.append((s, i, alive)))
    server.declare_alive("render", "w1")
    await eventually(lambda: ("render", "w1", True) in seen, "the token seen by the watch")
    assert ("render", "w1") in await client.alive("render")
    assert ("render", "w1", True) in seen
    await server.close()  # the token goes with the session
    await eventually(lambda: ("render", "w1", False) in seen, "the token's end seen by the watch")
    assert ("render", "w1", False) in seen
    assert ("render", "w1") not in await client.alive("render")


FROZEN_PEER = """
import asyncio, sys
from shared.bus import Bus
from shared.config import ZenohSettings

async def main():
    settings = ZenohSettings(mode="peer", connect=[sys.argv[1]], listen=[sys.argv[2]], lease_s=1.0)
    bus = await Bus.connect(settings, "c0")
    bus.declare_alive("evaluator", "frozen")
    print("ready", flush=True)
    await asyncio.sleep(3600)

asyncio.run(main())
"""


async def test_a_frozen_peer_with_a_short_lease_loses_its_token_after_that_lease(peers, endpoint, listen):
    """``[zenoh] lease_s``: a process frozen (SIGSTOP) keeps its token only as long as the lease it announced, here
    1 s instead of Zenoh's 10 s."""
    _, client = peers
    seen: list[tuple[str, str, bool, float]] = []
    client.watch_alive("evaluator", lambda s, i, alive: seen.append((s, i, alive, time.monotonic())))
    child = await asyncio.create_subprocess_exec(
        sys.executable, "-c", FROZEN_PEER, endpoint, listen()[0], stdout=asyncio.subprocess.PIPE
    )
    try:
        assert child.stdout is not None
        assert (await asyncio.wait_for(child.stdout.readline(), 30)).startswith(b"ready")
        await eventually(lambda: any(alive for *_, alive, _ in seen), "the frozen peer's token seen")
        child.send_signal(signal.SIGSTOP)
        frozen = time.monotonic()
        await eventually(lambda: any(not alive for *_, alive, _ in seen), "the token's end", timeout=8)
        gone = next(at for *_, alive, at in seen if not alive)
        assert gone - frozen < 6.0  # Zenoh's default lease would keep it 10 s
    finally:
        child.kill()
        await child.wait()
