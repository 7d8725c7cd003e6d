"""The OpenAI-compatible evaluator worker end to end: a real Zenoh worker talking HTTP to a real local server that
speaks Chat Completions (started by the test on a free port), which checks the request shape and injects the
failures a VLM endpoint produces: 429 with Retry-After, 503s, a body dripping past the deadline, malformed bodies,
refusals, truncation, bad JSON. Also: the response cache and its replay mode, concurrency limits, cancellation,
and that the API key never leaves the request header."""

from __future__ import annotations

import asyncio
import base64
import json
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.evaluator.chat import ChatClient, Message
from services.evaluator.service import EvaluatorService
from services.fusion.service import FusionService
from services.render.service import RenderService
from services.twin.service import TwinService
from shared import keys, tasks
from shared.errors import ConfigError, RemoteError
from shared.imaging import compose_layout, encode_png
from shared.messages import (
    AssessReply,
    AssessRequest,
    DecideRequest,
    ResetRequest,
    Segment,
    StageInfo,
    TaskContext,
)
from shared.settings.evaluator import OpenAIEvaluatorConfig
from shared.settings.project import ProjectConfig

from .conftest import eventually, health
from .vlm_servers import LoopbackHTTP, Seen, default_answer, http_response

KEY_ENV = "AG_TEST_VLM_KEY"
API_KEY = "sk-test-0123456789-SECRET-abcdef"
USAGE = {"prompt_tokens": 1200, "completion_tokens": 150, "total_tokens": 1350}


# ---------------------------------------------------------------------------------------- the server
@dataclass
class Reply:
    status: int = 200
    body: Any = None  # dict/list: JSON; str/bytes: sent as they are; None: a valid answer to the request
    content: str | None = None  # a completion with this message content (finish_reason below)
    finish_reason: str = "stop"
    refusal: str | None = None
    headers: dict[str, str] = field(default_factory=dict)
    drip_s: float = 0.0  # seconds between single bytes of the body
    delay_s: float = 0.0  # before the status line


def completion(content: str, finish_reason: str = "stop", refusal: str | None = None) -> dict[str, Any]:
    message: dict[str, Any] = {"role": "assistant", "content": content}
    if refusal is not None:
        message = {"role": "assistant", "content": None, "refusal": refusal}
    return {
        "id": "chatcmpl-test",
        "object": "chat.completion",
        "created": 0,
        "model": "test-vlm",
        "choices": [{"index": 0, "message": message, "finish_reason": finish_reason}],
        "usage": USAGE,
    }


class ChatServer(LoopbackHTTP):
    """POST /v1/chat/completions on the shared loopback plumbing; answers from ``script``, then validly."""

    def __init__(self) -> None:
        super().__init__()
        self.script: list[Reply | Callable[[Seen], Reply]] = []
        self.fallback: Callable[[Seen], Reply] = lambda seen: Reply()

    async def respond(self, seen: Seen, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        reply = self.script.pop(0) if self.script else self.fallback
        if callable(reply):
            reply = reply(seen)
        if reply.body is not None:
            body = reply.body
        else:
            content = reply.content if reply.content is not None else default_answer(seen)
            body = completion(content, reply.finish_reason, reply.refusal)
        data = (
            body
            if isinstance(body, bytes)
            else body.encode()
            if isinstance(body, str)
            else json.dumps(body).encode()
        )
        if reply.delay_s:  # think, but notice a client that hangs up meanwhile
            hangup = asyncio.ensure_future(reader.read(1))
            done, _ = await asyncio.wait({hangup}, timeout=reply.delay_s)
            if done:
                raise ConnectionResetError("the client hung up")
            hangup.cancel()
        response = http_response(reply.status, data, reply.headers)
        if reply.drip_s:
            head = len(response) - len(data)
            writer.write(response[:head])
            for k in range(len(data)):
                writer.write(data[k : k + 1])
                await writer.drain()
                await asyncio.sleep(reply.drip_s)
        else:
            writer.write(response)
        await writer.drain()


@pytest.fixture
async def server() -> AsyncIterator[ChatServer]:
    chat = ChatServer()
    await chat.start()
    try:
        yield chat
    finally:
        await chat.stop()


@pytest.fixture
def api_key(monkeypatch: pytest.MonkeyPatch) -> str:
    monkeypatch.setenv(KEY_ENV, API_KEY)
    return API_KEY


def evaluator(server: ChatServer, tmp_path: Path, name: str = "vlm", **settings: Any) -> dict[str, Any]:
    table: dict[str, Any] = {
        "name": name,
        "provider": "openai",
        "base_url": server.url,
        "model": "test-vlm",
        "api_key_env": KEY_ENV,
        "timeout_s": 20.0,
        "call_timeout_s": 10.0,
        "cache": "off",
        "cache_dir": str(tmp_path / "cache"),
        "price": {"prompt_usd_per_mtok": 1.25, "completion_usd_per_mtok": 10.0},
    }
    table.update(settings)
    return table


def with_evaluators(config: ProjectConfig, *tables: dict[str, Any]) -> ProjectConfig:
    data = config.model_dump()
    data["evaluators"] = list(tables)
    return ProjectConfig.model_validate(data)


def segments(ids=(1, 2, 3)) -> list[Segment]:
    out = []
    for k, cid in enumerate(ids):
        end = np.array([0.05 * k, 0.05, 0.85])
        waypoints = np.linspace([0.0, 0.0, 0.95], end, 6)
        out.append(Segment(id=cid, waypoints=waypoints, orientations=np.tile([1.0, 0.0, 0.0, 0.0], (6, 1))))
    return out


def layout(views=(1, 4, 7), ids=(1, 2, 3), shade: int = 90) -> bytes:
    tiles = [np.full((60, 80, 3), shade + 20 * k, dtype=np.uint8) for k in range(len(views))]
    return encode_png(compose_layout(tiles, list(views), list(ids)))


def question(kind="assess", prompt="structured", views=(1, 4, 7), step=0, shade=90) -> AssessRequest:
    return AssessRequest(
        episode_id="ep1",
        step=step,
        version=1,
        kind=kind,
        prompt=prompt,
        task=TaskContext(
            task="sponge_stacking",
            instruction="Put the yellow sponge on the blue sponge with aligned edges.",
            stage=StageInfo(index=0, count=2, name="grasp", description="grasp the yellow sponge"),
        ),
        segments=segments(),
        views=list(views),
        images=[layout(views, shade=shade)],
    )


async def ask(bus, request: AssessRequest, name: str = "vlm", timeout: float = 30.0) -> AssessReply:
    return await bus.request(keys.EVAL_ASSESS.key("c0", name), keys.EVAL_ASSESS, request, timeout)


async def start_vlm(start_service, config, *tables) -> EvaluatorService:
    project = with_evaluators(config, *tables)
    services = [await start_service(EvaluatorService, t["name"], project) for t in tables]  # each one ready
    return services[0]


def walk_objects(schema: dict[str, Any]):
    if schema.get("type") == "object":
        yield schema
        for sub in schema["properties"].values():
            yield from walk_objects(sub)
    elif schema.get("type") == "array":
        yield from walk_objects(schema["items"])


# ----------------------------------------------------------------------------------------------- tests
async def test_the_worker_sends_images_and_a_strict_schema_and_returns_validated_scores_with_cost(
    start_service, client_bus, config, server, api_key, tmp_path, caplog
):
    await start_vlm(start_service, config, evaluator(server, tmp_path, cache="readwrite"))
    request = question()
    reply = await ask(client_bus, request)

    (seen,) = server.seen
    assert seen.path == "/v1/chat/completions"
    assert seen.headers["authorization"] == f"Bearer {API_KEY}"
    body = seen.body
    assert body["model"] == "test-vlm" and body["max_tokens"] == 1024 and body["temperature"] == 0.0
    assert body["messages"][0]["role"] == "system" and body["messages"][1]["role"] == "user"
    (image,) = seen.images()
    assert image["detail"] == "high" and image["url"].startswith("data:image/png;base64,")
    assert base64.b64decode(image["url"].split(",", 1)[1]) == request.images[0]
    text = seen.text()
    for expected in ("T1: red", "T2: blue", "T3: green", "View 1, View 4, View 7", "grasp the yellow sponge"):
        assert expected in text
    response_format = body["response_format"]
    assert response_format["type"] == "json_schema"
    assert response_format["json_schema"]["strict"] is True
    schema = response_format["json_schema"]["schema"]  # the nested form llama.cpp enforces
    objects = list(walk_objects(schema))
    assert len(objects) == 3
    for node in objects:
        assert node["additionalProperties"] is False and node["required"] == list(node["properties"])
    view_item = schema["properties"]["views"]["items"]
    assert view_item["properties"]["view"]["enum"] == [1, 4, 7]
    candidate = view_item["properties"]["candidates"]["items"]
    assert candidate["properties"]["id"]["enum"] == [1, 2, 3]
    assert candidate["properties"]["safety"] == {"type": "integer", "minimum": 1, "maximum": 10}

    assert reply.provider == "openai" and reply.model == "test-vlm"
    assert reply.template_version == "structured-v4" and not reply.cached
    assert [v.view for v in reply.views] == [1, 4, 7] and all(v.valid for v in reply.views)
    assert [s.id for s in reply.views[0].scores] == [1, 2, 3]
    assert reply.views[0].scores[1].alignment == 8 and reply.views[1].clarity == 9
    assert reply.signals is not None and reply.signals.gripper == "none"
    assert (
        reply.usage.calls == 1 and reply.usage.prompt_tokens == 1200 and reply.usage.completion_tokens == 150
    )
    assert reply.usage.cost_usd == pytest.approx(1200 * 1.25e-6 + 150 * 10e-6)
    assert len(reply.raw) == 1 and json.loads(reply.raw[0])["views"][0]["view"] == 1

    again = await ask(client_bus, request)  # the same question: answered from the cache, no new call
    assert len(server.seen) == 1
    assert again.cached and again.usage.cached_calls == 1 and again.usage.calls == 0
    assert again.usage.cost_usd == 0 and again.views == reply.views
    files = list((tmp_path / "cache").rglob("*.json"))
    assert len(files) == 1
    stored = files[0].read_text()
    assert "sha256:" in stored and "base64" not in stored  # images are stored as digests
    for text in (stored, reply.model_dump_json(), again.model_dump_json(), caplog.text):
        assert API_KEY not in text


async def test_a_429_with_retry_after_is_waited_out_then_answered(
    start_service, client_bus, config, server, api_key, tmp_path
):
    await start_vlm(start_service, config, evaluator(server, tmp_path))
    server.script = [
        Reply(status=429, headers={"retry-after": "1"}, body={"error": {"message": "slow down"}})
    ]
    reply = await ask(client_bus, question())
    first, second = server.seen
    assert second.at - first.at >= 0.95  # the server's one second, not the SDK's 0.5 s backoff
    assert all(v.valid for v in reply.views) and reply.usage.retries == 1 and reply.usage.calls == 1


async def test_503_twice_then_success_is_answered_after_two_backed_off_retries(
    start_service, client_bus, config, server, api_key, tmp_path
):
    await start_vlm(start_service, config, evaluator(server, tmp_path))
    server.script = [
        Reply(status=503, body="upstream overloaded"),
        Reply(status=503, body="upstream overloaded"),
    ]
    reply = await ask(client_bus, question())
    assert len(server.seen) == 3
    gaps = [b.at - a.at for a, b in zip(server.seen, server.seen[1:], strict=False)]
    assert gaps[0] >= 0.3 and gaps[1] >= 0.7  # min(0.5 * 2^n, 8) * U(0.75, 1)
    assert all(v.valid for v in reply.views) and reply.usage.retries == 2


async def test_503_more_often_than_the_retries_allow_is_an_error_naming_the_status(
    start_service, client_bus, config, server, api_key, tmp_path
):
    service = await start_vlm(start_service, config, evaluator(server, tmp_path, max_retries=1))
    server.fallback = lambda seen: Reply(status=503, body={"error": {"message": "overloaded"}})
    with pytest.raises(RemoteError) as caught:
        await ask(client_bus, question())
    assert caught.value.code == "provider_error"
    assert "HTTP 503: overloaded (gave up after 1 retries)" in caught.value.remote_message
    assert len(server.seen) == 2
    health = service.health_detail()
    assert health["failures"] == 1 and health["errors"] == 1 and "HTTP 503" in str(health["last_error"])


async def test_a_body_dripping_past_the_deadline_is_cut_off_by_the_total_deadline(
    start_service, client_bus, config, server, api_key, tmp_path
):
    # A byte every 0.2 s never trips httpx's 1 s read timeout; only the total deadline per call ends it.
    await start_vlm(
        start_service, config, evaluator(server, tmp_path, timeout_s=2.5, call_timeout_s=1.0, max_retries=2)
    )
    server.fallback = lambda seen: Reply(drip_s=0.2)
    started = time.monotonic()
    with pytest.raises(RemoteError) as caught:
        await ask(client_bus, question(), timeout=10.0)
    elapsed = time.monotonic() - started
    assert caught.value.code == "timeout"
    assert "no complete response within" in caught.value.remote_message
    assert elapsed < 2.5 + 1.0  # answered within the evaluator's own deadline, before fusion's
    assert 1 <= len(server.seen) <= 3
    for seen in server.seen:  # every dripping connection was dropped by the client
        await asyncio.wait_for(seen.closed.wait(), 5.0)


@pytest.mark.parametrize(
    ("body", "reason"),
    [
        pytest.param(
            "<html><body>502 Bad Gateway</body></html>", "malformed response body (not JSON)", id="html"
        ),
        pytest.param(
            {"object": "chat.completion", "choices": []},
            "malformed response body: no choices",
            id="no-choices",
        ),
        pytest.param(
            {"error": {"message": "model overloaded"}},
            "error in a 2xx body: model overloaded",
            id="error-200",
        ),
        pytest.param({"choices": [{"index": 0}]}, "choices[0] has no message", id="no-message"),
        pytest.param(b'{"choices": [{"message": {"content": "{\\"vi', "not JSON", id="cut-body"),
    ],
)
async def test_a_malformed_body_is_a_clear_provider_error_and_is_not_retried(
    start_service, client_bus, config, server, api_key, tmp_path, body, reason
):
    await start_vlm(start_service, config, evaluator(server, tmp_path))
    server.script = [Reply(body=body)]
    with pytest.raises(RemoteError) as caught:
        await ask(client_bus, question())
    assert caught.value.code == "provider_error" and reason in caught.value.remote_message
    assert len(server.seen) == 1
    reply = await ask(client_bus, question())  # the worker keeps serving
    assert all(v.valid for v in reply.views)


async def test_an_unusable_answer_is_re_asked_once_with_its_errors_and_fixed_views_are_kept(
    start_service, client_bus, config, server, api_key, tmp_path
):
    await start_vlm(start_service, config, evaluator(server, tmp_path))

    def bad_view_4(seen: Seen) -> Reply:
        data = json.loads(default_answer(seen))
        data["views"][1]["candidates"][1]["safety"] = 11
        return Reply(content="Here you go:\n```json\n" + json.dumps(data) + "\n```")

    server.script = [bad_view_4]
    reply = await ask(client_bus, question())
    _, second = server.seen
    assert [m["role"] for m in second.body["messages"]] == ["system", "user", "assistant", "user"]
    assert second.body["messages"][2]["content"].startswith("Here you go")
    assert "view 4: T2: safety is 11, expected 1 to 10" in second.body["messages"][3]["content"]
    assert second.body["max_tokens"] == 4096
    assert all(v.valid for v in reply.views)
    assert reply.usage.calls == 2 and reply.usage.reasks == 1 and reply.usage.prompt_tokens == 2400
    assert len(reply.raw) == 2


async def test_an_answer_still_unusable_after_the_re_ask_marks_views_invalid_with_the_reason(
    start_service, client_bus, config, server, api_key, tmp_path
):
    await start_vlm(start_service, config, evaluator(server, tmp_path))

    def missing_t3_in_view_7(seen: Seen) -> Reply:
        data = json.loads(default_answer(seen))
        data["views"][2]["candidates"].pop()
        return Reply(content=json.dumps(data))

    server.script = [Reply(content="All three look fine, T2 is best."), missing_t3_in_view_7]
    reply = await ask(client_bus, question())
    assert len(server.seen) == 2
    assert [v.valid for v in reply.views] == [True, True, False]
    assert "view 7: no scores for T3" in reply.views[2].reason
    assert reply.signals is not None


async def test_an_answer_cut_off_at_max_tokens_is_asked_again_with_more_tokens(
    start_service, client_bus, config, server, api_key, tmp_path
):
    await start_vlm(start_service, config, evaluator(server, tmp_path, max_tokens=256, max_tokens_retry=2048))
    server.script = [
        Reply(content='{"views": [{"view": 1, "view_clarity": 7, "candidates": [{"id', finish_reason="length")
    ]
    reply = await ask(client_bus, question())
    assert [s.body["max_tokens"] for s in server.seen] == [256, 2048]
    assert server.seen[0].body["messages"] == server.seen[1].body["messages"]  # the same question, more room
    assert all(v.valid for v in reply.views) and reply.usage.reasks == 1 and reply.usage.calls == 2


async def test_a_refusal_marks_every_view_invalid_without_asking_again(
    start_service, client_bus, config, server, api_key, tmp_path
):
    await start_vlm(start_service, config, evaluator(server, tmp_path))
    server.script = [Reply(refusal="I can't help with that request.")]
    reply = await ask(client_bus, question())
    assert len(server.seen) == 1
    assert not any(v.valid for v in reply.views)
    assert all(v.reason == "refused: I can't help with that request." for v in reply.views)
    server.script = [Reply(content="I'm sorry, but I cannot assess these images.")]
    reply = await ask(client_bus, question(step=1))
    assert len(server.seen) == 2 and reply.views[0].reason.startswith("refused: I'm sorry")


async def test_auth_failures_are_not_retried_and_the_key_never_reaches_errors_or_logs(
    start_service, client_bus, config, server, api_key, tmp_path, caplog
):
    await start_vlm(start_service, config, evaluator(server, tmp_path))
    echo = {"error": {"message": f"Incorrect API key provided: {API_KEY}.", "code": "invalid_api_key"}}
    server.script = [Reply(status=401, body=echo, headers={"x-should-retry": "true"})]
    with pytest.raises(RemoteError) as caught:
        await ask(client_bus, question())
    assert len(server.seen) == 1
    assert caught.value.code == "provider_error" and "HTTP 401: Incorrect API key provided: ***" in str(
        caught.value
    )
    assert API_KEY not in str(caught.value) and API_KEY not in caplog.text


async def test_quirks_are_data_raw_base64_images_and_no_response_format(
    start_service, client_bus, config, server, api_key, tmp_path
):
    quirks = {
        "image_format": "raw_base64",
        "image_detail": "omit",
        "response_format": "none",
        "system_role": False,
    }
    await start_vlm(start_service, config, evaluator(server, tmp_path, quirks=quirks))
    server.fallback = lambda seen: Reply(content="Sure!\n```json\n" + default_answer(seen) + "\n```")
    request = question(kind="view", views=(4,))
    reply = await ask(client_bus, request)
    (seen,) = server.seen
    assert "response_format" not in seen.body
    assert [m["role"] for m in seen.body["messages"]] == ["user"]
    assert seen.text().startswith(
        "You are the visual evaluator"
    )  # the instructions folded into the user turn
    (image,) = seen.images()
    assert image == {"url": base64.b64encode(request.images[0]).decode()}  # GLM: bare base64, no detail
    assert '"view": 4, "view_clarity": <number 0-10>' in seen.text()  # the form is spelled out in the prompt
    assert reply.views[0].valid and reply.views[0].view == 4


async def test_holistic_and_pivot_prompts_use_their_own_templates_and_schemas(
    start_service, client_bus, config, server, api_key, tmp_path
):
    await start_vlm(start_service, config, evaluator(server, tmp_path))
    holistic = await ask(client_bus, question(prompt="holistic"))
    pivot = await ask(client_bus, question(prompt="pivot", views=(1,)))
    schema = server.seen[0].body["response_format"]["json_schema"]["schema"]
    candidate = schema["properties"]["views"]["items"]["properties"]["candidates"]["items"]
    assert list(candidate["properties"]) == ["id", "score"]
    assert holistic.template_version == "holistic-v4"
    assert all(len(set(s.as_vector())) == 1 for s in holistic.views[0].scores)
    picks = server.seen[1].body["response_format"]["json_schema"]["schema"]["properties"]["views"]["items"]
    assert picks["properties"]["picks"]["maxItems"] == 3
    assert pivot.template_version == "pivot-v4" and pivot.views[0].picks == [1]


async def test_replay_answers_only_from_the_cache_and_fails_clearly_on_a_miss(
    start_service, client_bus, config, server, api_key, tmp_path, monkeypatch
):
    record = evaluator(server, tmp_path, name="rec", cache="readwrite")
    # Replay needs neither the server nor the key: another URL and no key in the environment.
    replay = evaluator(server, tmp_path, name="rep", cache="replay", base_url="http://127.0.0.1:9/v1")
    replay["api_key_env"] = "AG_TEST_UNSET_KEY"
    monkeypatch.delenv("AG_TEST_UNSET_KEY", raising=False)
    await start_vlm(start_service, config, record, replay)
    recorded = await ask(client_bus, question(), name="rec")
    replayed = await ask(client_bus, question(), name="rep")
    assert len(server.seen) == 1
    assert replayed.cached and replayed.views == recorded.views and replayed.signals == recorded.signals
    with pytest.raises(RemoteError) as caught:
        await ask(client_bus, question(shade=30), name="rep")  # other image bytes: another key
    assert caught.value.code == "cache_miss"
    assert "replay mode and no cached response" in caught.value.remote_message
    assert len(server.seen) == 1


async def test_max_concurrency_bounds_the_calls_in_flight(
    start_service, client_bus, config, server, api_key, tmp_path
):
    await start_vlm(
        start_service,
        config,
        evaluator(server, tmp_path, name="one", max_concurrency=1),
        evaluator(server, tmp_path, name="three", max_concurrency=3),
    )
    server.fallback = lambda seen: Reply(delay_s=0.3)
    await asyncio.gather(*(ask(client_bus, question(step=k), name="one") for k in range(3)))
    assert server.max_in_flight == 1
    server.max_in_flight = 0
    await asyncio.gather(*(ask(client_bus, question(step=k), name="three") for k in range(3)))
    assert server.max_in_flight == 3


async def test_cancelling_a_call_cancels_the_request_and_its_retries(server, api_key):
    spec = OpenAIEvaluatorConfig(
        name="vlm", provider="openai", base_url=server.url, model="test-vlm", api_key_env=KEY_ENV
    )
    client = ChatClient(spec, API_KEY)
    server.fallback = lambda seen: Reply(delay_s=30.0)
    loop = asyncio.get_running_loop()
    call = asyncio.create_task(
        client.complete(
            [Message.text("user", "hi")],
            max_tokens=64,
            schema=None,
            schema_name="x",
            template_version="t",
            deadline=loop.time() + 60,
        )
    )
    await eventually(lambda: server.seen, "the call reached the server", timeout=5.0)
    call.cancel()
    with pytest.raises(asyncio.CancelledError):
        await call
    await asyncio.wait_for(server.seen[0].closed.wait(), 5.0)  # the connection was dropped
    await asyncio.sleep(1.0)  # a negative check: give a retry (none must come) a second to show up
    assert len(server.seen) == 1  # and nothing was retried
    await client.close()


async def test_a_missing_api_key_stops_the_worker_from_starting(
    start_service, config, server, tmp_path, monkeypatch
):
    monkeypatch.delenv(KEY_ENV, raising=False)
    with pytest.raises(ConfigError, match=f"environment variable {KEY_ENV} \\(api_key_env\\) is not set"):
        await start_vlm(start_service, config, evaluator(server, tmp_path))


async def test_fusion_decides_a_real_step_with_the_vlm_worker(
    start_service, client_bus, config, server, api_key, tmp_path
):
    project = with_evaluators(config, evaluator(server, tmp_path))
    for service, instance in (
        (TwinService, "main"),
        (RenderService, "w0"),
        (EvaluatorService, "vlm"),
        (FusionService, "main"),
    ):
        await start_service(service, instance, project)
    await eventually(  # fusion follows the workers' tokens: all of them, so every run shares the views alike
        lambda: health(client_bus, "fusion"),
        "fusion sees the render worker",
        until=lambda h: h.detail["render_workers"] == 1,
    )
    reset = await client_bus.request(
        keys.TWIN_RESET.key("c0", "main"),
        keys.TWIN_RESET,
        ResetRequest(episode_id="ep1", task="sponge_stacking", seed=0),
        20.0,
    )
    here = np.array(reset.state.tcp.position)
    targets = [here + np.array(d) for d in ((0.08, 0.0, -0.05), (-0.08, 0.0, -0.05), (0.0, 0.08, -0.05))]
    segs = [
        Segment(
            id=i + 1,
            waypoints=np.linspace(here, t, 5),
            orientations=np.tile(reset.state.tcp.orientation, (5, 1)),
        )
        for i, t in enumerate(targets)
    ]
    decision = await client_bus.request(
        keys.FUSION_DECIDE.key("c0", "main"),
        keys.FUSION_DECIDE,
        DecideRequest(
            episode_id="ep1",
            step=0,
            version=reset.state.version,
            task=tasks.load_task("sponge_stacking").context(0),
            segments=segs,
            evaluators=["vlm"],
        ),
        60.0,
    )
    assert decision.chosen == 1  # the fake model's task_alignment is 10 - id
    assert len(server.seen) == 9  # 8 single-view ranking prompts and the 3-view assessment
    shapes = sorted(
        len(
            s.body["response_format"]["json_schema"]["schema"]["properties"]["views"]["items"]["properties"][
                "view"
            ]["enum"]
        )
        for s in server.seen
    )
    assert shapes == [1] * 8 + [3]
    outcome = decision.evaluators[0]
    assert outcome.ok and outcome.prompt_tokens == 9 * 1200 and outcome.cost_usd > 0


async def test_a_failed_re_ask_keeps_the_views_the_first_answer_got_right(
    start_service, client_bus, config, server, api_key, tmp_path
):
    await start_vlm(start_service, config, evaluator(server, tmp_path))

    def bad_view_4(seen: Seen) -> Reply:
        data = json.loads(default_answer(seen))
        data["views"][1]["view_clarity"] = "crisp"
        return Reply(content=json.dumps(data))

    server.script = [bad_view_4, Reply(status=400, body={"error": {"message": "context too long"}})]
    reply = await ask(client_bus, question())
    assert len(server.seen) == 2
    assert [v.valid for v in reply.views] == [True, False, True]
    assert "view 4: view_clarity must be a number from 0 to 10, got 'crisp'" in reply.views[1].reason
    assert "the re-ask failed" in reply.reason and "HTTP 400: context too long" in reply.reason
    assert reply.usage.calls == 1 and reply.usage.reasks == 1
