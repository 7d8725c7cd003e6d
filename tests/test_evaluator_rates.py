"""Client-side rate limits of a VLM evaluator (``services/evaluator/ratelimit.py``): requests and tokens per
minute over a moving window, the server's ``Retry-After`` for every call of the worker, all within the deadline.
The limiter runs on real time (with a short window here); the evaluator against a real local server."""

from __future__ import annotations

import asyncio

import pytest

from services.evaluator.providers import OpenAIProvider
from services.evaluator.ratelimit import RateLimiter, estimate_tokens
from shared.errors import ProviderError
from shared.settings.evaluator import OpenAIEvaluatorConfig

from .conftest import eventually
from .test_evaluator_openai import ChatServer, Reply, question
from .vlm_servers import OpenAIChat

WINDOW = 0.6


async def admitted_at(limiter: RateLimiter, tokens: int) -> float:
    loop = asyncio.get_running_loop()
    await limiter.acquire(tokens, loop.time() + 10)
    return loop.time()


async def test_requests_per_minute_holds_an_attempt_until_the_oldest_leaves_the_window():
    limiter = RateLimiter(requests_per_minute=2, tokens_per_minute=None, window_s=WINDOW)
    first = await admitted_at(limiter, 1)
    second = await admitted_at(limiter, 1)
    third = await admitted_at(limiter, 1)
    assert second - first < 0.1 and third - first >= WINDOW - 0.01
    assert limiter.waited_s >= WINDOW - (second - first) - 0.02


async def test_tokens_per_minute_counts_what_the_server_reported_and_admits_a_large_call_alone():
    limiter = RateLimiter(requests_per_minute=None, tokens_per_minute=1000, window_s=WINDOW)
    loop = asyncio.get_running_loop()
    start = loop.time()
    slot = await limiter.acquire(900, start + 10)  # the estimate: prompt and the whole completion limit
    limiter.settle(slot, 300)  # what the server reported
    fits = await admitted_at(limiter, 600)
    assert fits - start < 0.1  # 300 + 600 <= 1000: the settled count, not the estimate
    later = await admitted_at(limiter, 600)  # 900 + 600 > 1000: until the first leaves
    assert later - start >= WINDOW - 0.01
    huge = await admitted_at(limiter, 5000)  # more than the limit: alone, once the window is empty
    assert huge - later >= WINDOW - 0.01


async def test_a_wait_past_the_deadline_is_a_timeout_at_once_naming_the_limit():
    limiter = RateLimiter(requests_per_minute=1, tokens_per_minute=None, name="paid", window_s=30.0)
    loop = asyncio.get_running_loop()
    await limiter.acquire(1, loop.time() + 10)
    started = loop.time()
    with pytest.raises(ProviderError) as caught:
        await limiter.acquire(1, loop.time() + 5)
    assert loop.time() - started < 0.1 and caught.value.code == "timeout"
    assert (
        "evaluator paid: requests_per_minute 1 leaves no room for a request before the answer's deadline"
        in (str(caught.value))
    )


def test_an_estimate_counts_the_text_the_images_and_the_completion_limit():
    body = {
        "messages": [
            {"role": "system", "content": "x" * 400},
            {
                "role": "user",
                "content": [{"type": "text", "text": "y" * 40}, {"type": "image_url", "image_url": {}}],
            },
        ]
    }
    assert estimate_tokens(body, 1024) == 110 + 1000 + 1024


def spec(server: ChatServer | OpenAIChat, tmp_path, **settings) -> OpenAIEvaluatorConfig:
    return OpenAIEvaluatorConfig.model_validate(
        {
            "name": "paid",
            "provider": "openai",
            "base_url": server.url,
            "model": "test-vlm",
            "timeout_s": 5.0,
            "call_timeout_s": 4.0,
            "cache": "off",
            "cache_dir": str(tmp_path / "cache"),
            **settings,
        }
    )


async def test_an_evaluator_keeps_under_its_requests_per_minute(tmp_path):
    server = OpenAIChat()
    await server.start()
    provider = OpenAIProvider(spec(server, tmp_path, requests_per_minute=2))
    await provider.start()
    try:
        for step in (0, 1):
            assert all(
                v.valid for v in (await provider.assess(question(kind="view", views=(1,), step=step))).views
            )
        with pytest.raises(ProviderError) as caught:
            await provider.assess(question(kind="view", views=(1,), step=2))
    finally:
        await provider.stop()
        await server.stop()
    assert caught.value.code == "timeout" and "requests_per_minute 2 leaves no room" in caught.value.message
    assert len(server.seen) == 2  # the third never reached the server


async def test_a_429s_retry_after_holds_every_call_of_the_worker(tmp_path):
    server = ChatServer()
    await server.start()
    server.script = [
        Reply(status=429, headers={"retry-after": "1"}, body={"error": {"message": "slow down"}})
    ]
    provider = OpenAIProvider(spec(server, tmp_path))
    await provider.start()
    try:
        first = asyncio.create_task(provider.assess(question(kind="view", views=(1,))))
        await eventually(lambda: server.seen, "the first question reached the server")
        # Deliberate: the 429 is back by then; a question asked now must wait out the server's second too.
        await asyncio.sleep(0.2)
        second = await provider.assess(question(kind="view", views=(4,), step=1))
        await first
    finally:
        await provider.stop()
        await server.stop()
    refused, *later = server.seen
    assert len(later) == 2 and all(s.at - refused.at >= 0.95 for s in later)
    assert second.views[0].valid
