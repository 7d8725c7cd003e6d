"""The evaluator against local servers that behave like the real ones (``tests/vlm_servers.py``: OpenAI chat and
reasoning models, Ollama's /v1, vLLM, llama.cpp's server, GLM-4V, each written from that server's source or docs
with its real error bodies): a default-configured evaluator adapts once to each server's refusals, says so in one
line, remembers it, records it with the answers and the cache (replay asks the recorded bodies), never overrides a
quirk the config sets; every default evaluator runs a whole episode against every server; ``ag vlm probe``."""

from __future__ import annotations

import asyncio
import json
import logging
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import httpx
import pytest

from services.cli.main import main as ag_main
from services.cli.replay import Replayer
from services.control.service import ControlService
from services.control.store import EpisodeStore
from services.evaluator import adapt
from services.evaluator.chat import ChatClient, Message, Part
from services.evaluator.providers import OpenAIProvider
from services.evaluator.service import EvaluatorService
from services.executor.service import ExecutorService
from services.fusion.service import FusionService
from services.render.service import RenderService
from services.twin.service import TwinService
from shared.config import PROJECT_ROOT
from shared.errors import CacheMiss, ProviderError
from shared.settings.evaluator import OpenAIEvaluatorConfig
from shared.settings.project import ProjectConfig

from .conftest import ended, episode_until, subprocess_env, whole_episode
from .test_evaluator_openai import layout, question
from .vlm_servers import (
    GLM4V,
    GLM_IMAGE_REFUSAL,
    MEDIA_URL_REFUSAL,
    NO_MMPROJ,
    VLLM,
    XGRAMMAR_REFUSAL,
    CompatServer,
    LlamaCpp,
    Ollama,
    OpenAIChat,
    OpenAIReasoning,
    ServerRefusal,
    in_thread,
)

KEY_ENV = "AG_TEST_PROBE_KEY"
API_KEY = "sk-probe-0123456789-SECRET"
PRICE = {"prompt_usd_per_mtok": 2.0, "completion_usd_per_mtok": 8.0}
SWITCHED = re.compile(r"quirks\.(\w+) switched from (\S+) to (\S+) for this worker's lifetime")

# Each server at its own defaults, and what a default-configured evaluator must switch to talk to it.
DEFAULT_SERVERS: dict[str, tuple[type[CompatServer], dict[str, Any], list[str]]] = {
    "openai": (OpenAIChat, {}, []),
    "openai-reasoning": (
        OpenAIReasoning,
        {},
        ['max_tokens_field="max_completion_tokens"', "send_temperature=false"],
    ),
    "ollama": (Ollama, {}, []),
    "vllm": (VLLM, {}, ["schema_bounds=false"]),
    "llama-cpp": (LlamaCpp, {}, []),
    "glm-4v": (GLM4V, {}, ['image_format="raw_base64"']),
}
# Variants the servers' sources describe: older builds, other chat templates, other models.
VARIANTS: dict[str, tuple[type[CompatServer], dict[str, Any], list[str]]] = {
    "o1-mini-system-role": (
        OpenAIReasoning,
        {"system_role": False},
        ['max_tokens_field="max_completion_tokens"', "send_temperature=false", "system_role=false"],
    ),
    "openai-bounds-not-permitted": (OpenAIChat, {"bounds_permitted": False}, ["schema_bounds=false"]),
    "vllm-older-xgrammar": (VLLM, {"older_xgrammar": True}, ["schema_bounds=false"]),
    "vllm-no-system-template": (VLLM, {"system_role": False}, ["schema_bounds=false", "system_role=false"]),
    "llama-cpp-before-json-schema": (
        LlamaCpp,
        {"json_schema_type": False},
        ['response_format="json_object"'],
    ),
}


def table(server: CompatServer, tmp_path: Path, name: str = "vlm", **settings: Any) -> dict[str, Any]:
    """A default-configured evaluator for ``server``: no quirks set."""
    return {
        "name": name,
        "provider": "openai",
        "base_url": server.url,
        "model": "test-vlm",
        "timeout_s": 20.0,
        "call_timeout_s": 10.0,
        "max_retries": 0,
        "cache": "off",
        "cache_dir": str(tmp_path / "cache"),
        "price": PRICE,
        **settings,
    }


async def started(server_type: type[CompatServer], options: dict[str, Any]) -> CompatServer:
    server = server_type(**options)
    await server.start()
    return server


async def provider_for(settings: dict[str, Any]) -> OpenAIProvider:
    provider = OpenAIProvider(OpenAIEvaluatorConfig.model_validate(settings))
    await provider.start()
    return provider


def switched(caplog: pytest.LogCaptureFixture) -> list[tuple[str, str, str]]:
    return [m.groups() for r in caplog.records if (m := SWITCHED.search(r.getMessage()))]


# ----------------------------------------------------------------------------------- adapting, once
@pytest.mark.parametrize(
    ("server_type", "options", "expected"),
    [pytest.param(*case, id=name) for name, case in {**DEFAULT_SERVERS, **VARIANTS}.items()],
)
async def test_a_default_evaluator_adapts_once_to_each_servers_refusals_and_remembers(
    tmp_path, caplog, server_type, options, expected
):
    caplog.set_level(logging.INFO, logger="ag.evaluator")
    server = await started(server_type, options)
    provider = await provider_for(table(server, tmp_path))
    try:
        first = await provider.assess(question())
        refused = len(server.refusals)
        second = await provider.assess(question(kind="view", views=(4,), step=1))
    finally:
        await provider.stop()
        await server.stop()
    for reply in (first, second):
        assert all(v.valid for v in reply.views) and reply.signals is not None, reply
        assert reply.adapted == expected
    assert refused == len(expected)  # one refusal per quirk: each names one parameter
    assert len(server.refusals) == refused  # remembered: the second question is asked as adapted at once
    lines = [r.getMessage() for r in caplog.records if SWITCHED.search(r.getMessage())]
    assert sorted(f"{q}={new}" for q, _old, new in switched(caplog)) == expected  # one line per switch
    for line, (status, _body) in zip(
        lines, server.refusals, strict=True
    ):  # each says why: the server's words
        assert f"answered HTTP {status}: " in line
    last = server.seen[-1].body
    if 'max_tokens_field="max_completion_tokens"' in expected:
        assert "max_completion_tokens" in last and "max_tokens" not in last and "temperature" not in last
    if 'image_format="raw_base64"' in expected:
        assert not any(i["url"].startswith("data:") for i in server.seen[-1].images())
    if "system_role=false" in expected:
        assert [m["role"] for m in last["messages"]] == ["user"]
    if "schema_bounds=false" in expected:
        assert not adapt.has_bounds(last["response_format"]["json_schema"]["schema"])
    health = str(provider.health_detail()["adapted"])
    assert sorted(health.split(", ") if health else []) == [e.replace("=", " = ", 1) for e in expected]


async def test_concurrent_questions_refused_alike_switch_the_quirk_once(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="ag.evaluator")
    server = await started(OpenAIReasoning, {})
    provider = await provider_for(table(server, tmp_path))
    try:
        replies = await asyncio.gather(
            *(provider.assess(question(kind="view", views=(v,), step=v)) for v in (1, 2, 3, 4, 5, 6, 7, 8))
        )
    finally:
        await provider.stop()
        await server.stop()
    assert all(r.views[0].valid for r in replies)
    assert [quirk for quirk, _, _ in switched(caplog)] == ["max_tokens_field", "send_temperature"]
    assert len(server.seen) - len(server.refusals) == 8


@pytest.mark.parametrize(
    ("server_type", "quirks", "refused", "kept"),
    [
        pytest.param(
            OpenAIReasoning,
            {"max_tokens_field": "max_tokens"},
            "HTTP 400: Unsupported parameter: 'max_tokens' is not supported",
            'quirks.max_tokens_field = "max_tokens"',
            id="reasoning-max-tokens",
        ),
        pytest.param(
            Ollama,
            {"image_format": "raw_base64"},
            "HTTP 400: invalid image input",
            'quirks.image_format = "raw_base64"',
            id="ollama-bare-base64",
        ),
    ],
)
async def test_a_quirk_the_config_sets_is_kept_and_the_refusal_says_so(
    tmp_path, caplog, server_type, quirks, refused, kept
):
    server = await started(server_type, {})
    provider = await provider_for(table(server, tmp_path, quirks=quirks))
    try:
        with pytest.raises(ProviderError) as caught:
            await provider.assess(question())
    finally:
        await provider.stop()
        await server.stop()
    assert refused in caught.value.message
    assert (
        f"the server refuses what {kept} sends; it is set in the config, so it is kept"
        in caught.value.message
    )
    assert len(server.seen) == 1 and not switched(caplog)


async def test_adaptations_are_recorded_with_the_cache_and_replay_asks_what_was_sent(tmp_path, monkeypatch):
    server = await started(OpenAIReasoning, {})
    recording = table(server, tmp_path, cache="readwrite")
    recorder = await provider_for(recording)
    try:
        recorded = await recorder.assess(question())
    finally:
        await recorder.stop()
        await server.stop()
    entries = [json.loads(p.read_text()) for p in (tmp_path / "cache").glob("??/*.json")]
    (entry,) = entries  # the refused requests got no answer: nothing of theirs is cached
    assert entry["adapted"] == {"max_tokens_field": "max_completion_tokens", "send_temperature": False}
    assert "max_completion_tokens" in entry["request"] and "temperature" not in entry["request"]
    (note,) = (tmp_path / "cache" / "adaptations").glob("*.json")
    assert "Unsupported parameter: 'max_tokens'" in json.loads(note.read_text())["why"]["max_tokens_field"]

    # Replay: no server, the same configured quirks: the recorded adaptations rebuild the recorded bodies.
    offline = {**recording, "cache": "replay", "base_url": "http://127.0.0.1:9/v1"}
    replayer = await provider_for(offline)
    try:
        replayed = await replayer.assess(question())
    finally:
        await replayer.stop()
    assert replayed.cached and replayed.views == recorded.views and replayed.adapted == recorded.adapted

    # A config that sets the refused quirk itself wins in replay too: its bodies were never recorded.
    explicit = {**offline, "quirks": {"send_temperature": True}}
    replayer = await provider_for(explicit)
    try:
        with pytest.raises(CacheMiss):
            await replayer.assess(question())
    finally:
        await replayer.stop()


# ------------------------------------------------------------------------ the refusals, word for word
def _sent(**quirks: Any) -> tuple[dict[str, Any], Any]:
    spec = OpenAIEvaluatorConfig(
        name="v", provider="openai", base_url="http://127.0.0.1:9/v1", model="m", quirks=quirks
    )
    client = ChatClient(spec, None)
    schema = {"type": "object", "properties": {"n": {"type": "integer", "minimum": 1, "maximum": 10}}}
    messages = [Message.text("system", "s"), Message("user", (Part(text="q"), Part(image=layout())))]
    return client.body(messages, 64, schema, "x"), client.quirks


REFUSALS = [
    (
        OpenAIReasoning().max_tokens_refusal(),
        {},
        ("max_tokens_field", "max_completion_tokens"),
        "openai-max-tokens",
    ),
    (OpenAIReasoning().temperature_refusal(0), {}, ("send_temperature", False), "openai-temperature"),
    (OpenAIReasoning().system_refusal(0), {}, ("system_role", False), "o1-mini-system"),
    (
        OpenAIChat().bounds_refusal("review", ("properties", "value"), "minimum"),
        {},
        ("schema_bounds", False),
        "openai-minimum",
    ),
    (VLLM().error(400, XGRAMMAR_REFUSAL), {}, ("schema_bounds", False), "vllm-xgrammar"),
    (
        VLLM().error(400, XGRAMMAR_REFUSAL),
        {"schema_bounds": False},
        ("response_format", "json_object"),
        "vllm-xgrammar-without-bounds",
    ),
    (
        VLLM().error(400, MEDIA_URL_REFUSAL),
        {"image_format": "raw_base64"},
        ("image_format", "data_url"),
        "vllm-bare-base64",
    ),
    (
        Ollama().error(400, "invalid image input"),
        {"image_format": "raw_base64"},
        ("image_format", "data_url"),
        "ollama-bare-base64",
    ),
    (
        LlamaCpp().response_format_refusal("json_schema"),
        {},
        ("response_format", "json_object"),
        "llama-cpp-type",
    ),
    (GLM4V().error(400, GLM_IMAGE_REFUSAL), {}, ("image_format", "raw_base64"), "glm-1210"),
    (
        ServerRefusal(
            422,
            {
                "detail": [
                    {
                        "loc": ["body", "messages", 1, "content", 1, "image_url", "detail"],
                        "msg": "Input should be 'auto', 'low' or 'high'",
                        "type": "literal_error",
                    }
                ]
            },
        ),
        {},
        ("image_detail", "omit"),
        "fastapi-detail",
    ),
    (
        OpenAIChat().openai_error(
            "This model's maximum context length is 8192 tokens. However, your messages resulted in 9000 tokens "
            "(including 765 in the images).",
            "messages",
            "context_length_exceeded",
        ),
        {},
        None,
        "context-length-is-no-parameter",
    ),
    (OpenAIReasoning().temperature_refusal(0), {"send_temperature": False}, None, "nothing-to-take-away"),
    (
        LlamaCpp().error(500, "Invalid image_url.url value"),
        {"image_format": "raw_base64"},
        None,
        "500-is-no-refusal",
    ),
]


@pytest.mark.parametrize(
    ("refusal", "quirks", "expected"), [pytest.param(*case[:3], id=case[3]) for case in REFUSALS]
)
def test_each_servers_words_switch_the_one_quirk_that_takes_the_refused_parameter_away(
    refusal, quirks, expected
):
    sent, current = _sent(**quirks)
    parsed = adapt.Refusal.parse(refusal.status, json.dumps(refusal.body, ensure_ascii=False))
    assert adapt.propose(parsed, sent, current) == expected


def test_a_server_without_image_input_is_told_apart_from_a_refused_encoding():
    sent, current = _sent()
    for words in (NO_MMPROJ, "Qwen2-7B is not a multimodal model"):
        refusal = adapt.Refusal.parse(400, json.dumps({"error": {"message": words}}))
        assert adapt.no_images(refusal) and adapt.propose(refusal, sent, current) is None


# ------------------------------------------------------------------------------ a whole episode each
async def whole_system_episode(start_service, project: ProjectConfig) -> dict[str, Any]:
    """Every service in this process (twin, a render worker, one worker per evaluator, fusion, the simulated world,
    control) and one sponge_stacking episode through the REST API with all the evaluators, returned whole."""
    names = [e.name for e in project.evaluators]
    for service, instance in (
        (TwinService, "main"),
        (RenderService, "w0"),
        *((EvaluatorService, name) for name in names),
        (FusionService, "main"),
        (ExecutorService, "main"),
    ):
        await start_service(service, instance, project)
    control = await start_service(ControlService, "main", project)
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{control.port}", timeout=30) as client:
        response = await client.post(
            "/episodes", json={"task": "sponge_stacking", "seed": 0, "evaluators": names}
        )
        assert response.status_code == 201, response.text
        episode = response.json()["id"]
        await episode_until(client, episode, ended, timeout=120)
        return await whole_episode(client, episode)


@pytest.mark.slow  # six evaluators and the services in one system: 7-9 s
async def test_every_default_evaluator_runs_a_whole_episode_against_every_server(
    start_service, config, tmp_path, caplog
):
    """Every default evaluator table runs a whole episode against its local VLM test server. Slow: six
    evaluators against six local VLM test servers and the services, through a whole episode (7-9 s)."""
    caplog.set_level(logging.INFO, logger="ag.evaluator")
    servers = {name: await started(kind, options) for name, (kind, options, _) in DEFAULT_SERVERS.items()}
    try:
        data = config.model_dump()
        # The evaluators as a config file holds them: no quirk set (a dumped table would set every one).
        data["evaluators"] = [
            table(server, tmp_path, name=name, timeout_s=30.0, cache="readwrite")
            for name, server in servers.items()
        ]
        data["planner"]["max_steps"] = 2
        project = ProjectConfig.model_validate(data)
        record = await whole_system_episode(start_service, project)
    finally:
        for server in servers.values():
            await server.stop()
    assert record["status"] == "failed" and "step limit of 2 reached" in record["reason"], record
    assert len(record["steps"]) == 2
    for step in record["steps"]:
        outcomes = {o["evaluator"]: o for o in step["evaluators"]}
        assert set(outcomes) == set(servers)
        for name, (_, _, expected) in DEFAULT_SERVERS.items():
            assert outcomes[name]["ok"] and outcomes[name]["answered"], (name, outcomes[name])
            assert outcomes[name]["adapted"] == expected, name
        assert step["chosen"] is not None
    lines = switched(caplog)
    assert sorted(f"{q}={n}" for q, _, n in lines) == sorted(
        e for *_, x in DEFAULT_SERVERS.values() for e in x
    )

    # ag replay, offline: every evaluator in replay mode at a dead URL asks the recorded (adapted) bodies again.
    data["evaluators"] = [
        {**t, "cache": "replay", "base_url": "http://127.0.0.1:9/v1"} for t in data["evaluators"]
    ]
    offline = ProjectConfig.model_validate(data)
    with EpisodeStore.existing(Path(offline.control.store)) as store:
        replayer = Replayer(offline, list(servers), store)
        try:
            replayed = await replayer.replay(store.require(record["id"]))
        finally:
            await replayer.close()
    assert replayed["decisions"] == 2 and replayed["differing"] == 0, [r["reason"] for r in replayed["steps"]]
    assert all(row["cached"] for row in replayed["steps"])


async def test_an_episode_that_reaches_its_cost_budget_ends_failed_naming_it_with_its_steps_whole(
    start_service, config, tmp_path
):
    server = await started(OpenAIChat, {})
    try:
        data = config.model_dump()
        data["evaluators"] = [table(server, tmp_path, name="paid", timeout_s=30.0)]
        data["planner"]["max_steps"] = 4
        data["control"]["max_cost_usd"] = 0.01  # a step of 9 calls costs ~0.04 USD at PRICE
        record = await whole_system_episode(start_service, ProjectConfig.model_validate(data))
    finally:
        await server.stop()
    assert record["status"] == "failed", record
    assert record["reason"].startswith("cost budget of 0.01 USD reached ([control] max_cost_usd): ")
    (step,) = record["steps"]  # the step that crossed it, whole: decided, validated, executed
    assert step["chosen"] is not None and step["outcome"].startswith("executed"), step["outcome"]
    (outcome,) = step["evaluators"]
    assert outcome["cost_usd"] >= 0.01 and record["cost_usd"] == pytest.approx(outcome["cost_usd"])
    assert f"{record['cost_usd']:.4f} USD spent in 1 steps" in record["reason"]


# ---------------------------------------------------------------------------------------- ag vlm probe
def probe_config(tmp_path: Path, server: CompatServer, **settings: Any) -> Path:
    """configs/default.toml with one VLM evaluator for ``server``."""
    entry = {**table(server, tmp_path), "api_key_env": KEY_ENV, **settings}
    entry.pop("cache_dir")
    lines = ["", "[[evaluators]]"]
    for key, value in entry.items():
        lines.append(f"{key} = {_toml(value)}")
    path = tmp_path / "probe.toml"
    path.write_text((PROJECT_ROOT / "configs" / "default.toml").read_text() + "\n".join(lines) + "\n")
    return path


def _toml(value: Any) -> str:
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + " }"
    return adapt.toml_value(value)


def probe(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = ag_main(["vlm", "probe", *argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize(
    ("server_type", "options", "expected"),
    [pytest.param(*case, id=name) for name, case in DEFAULT_SERVERS.items()],
)
def test_the_probe_reports_what_each_server_takes_and_the_quirks_to_paste(
    tmp_path, capsys, monkeypatch, server_type, options, expected
):
    monkeypatch.setenv(KEY_ENV, API_KEY)
    with in_thread(server_type(**options)) as server:
        code, out, err = probe(
            capsys, "--evaluator", "vlm", "--config", str(probe_config(tmp_path, server)), "--json"
        )
    assert code == 0, (out, err)
    result = json.loads(out)
    assert result["ok"] and result["reason"] == ""
    assert result["reachable"] and result["image_accepted"] and result["image_seen"]
    assert result["answers_valid"] and result["reasks"] == 0
    assert result["token_field"] == result["quirks"].get("max_tokens_field", "max_tokens")
    assert result["token_limit_honoured"]
    assert result["temperature_accepted"] is ("send_temperature=false" not in expected)
    assert result["structured_output"] == "json_schema"
    assert result["median_latency_ms"] > 0 and result["calls_per_step"] == 9
    view, whole = result["tokens_per_answer"]["view"], result["tokens_per_answer"]["assess"]
    assert view["prompt"] > 0 and whole["completion"] > view["completion"] > 0
    per_view = (view["prompt"] * 2.0 + view["completion"] * 8.0) / 1e6
    assert result["cost_per_call_usd"] == pytest.approx(per_view, rel=0.01)
    per_assess = (whole["prompt"] * 2.0 + whole["completion"] * 8.0) / 1e6
    assert result["cost_per_step_usd"] == pytest.approx(8 * per_view + per_assess, rel=0.01)
    mixed = {k: round((8 * view[k] + whole[k]) / 9) for k in ("prompt", "completion")}  # a step's mean call
    assert result["tokens_per_call"] == mixed
    assert (
        result["tokens_per_call_toml"]
        == f"tokens_per_call = {{ prompt = {mixed['prompt']}, completion = {mixed['completion']} }}"
    )
    assert [f"{k}={adapt.toml_value(v)}" for k, v in sorted(result["quirks"].items())] == sorted(expected)
    if expected:
        assert result["quirks_toml"].startswith("quirks = { ")
        assert [a["quirk"] for a in result["adaptations"]] == [e.split("=")[0] for e in expected]
    assert API_KEY not in out + err
    assert server.seen[0].headers["authorization"] == f"Bearer {API_KEY}"


def test_the_probe_asks_in_json_mode_when_the_config_chooses_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv(KEY_ENV, API_KEY)
    with in_thread(OpenAIChat()) as server:
        path = probe_config(tmp_path, server, quirks={"response_format": "json_object"})
        code, out, _ = probe(capsys, "--evaluator", "vlm", "--config", str(path), "--json")
    result = json.loads(out)
    assert code == 0 and result["structured_output"] == "json_object" and result["answers_valid"], result
    assert not server.refusals and all(
        s.body["response_format"] == {"type": "json_object"} for s in server.seen
    )


def test_the_probe_finds_the_token_field_ollama_reads_when_the_config_names_the_other(
    tmp_path, capsys, monkeypatch
):
    monkeypatch.setenv(KEY_ENV, API_KEY)
    with in_thread(Ollama()) as server:
        path = probe_config(tmp_path, server, quirks={"max_tokens_field": "max_completion_tokens"})
        code, out, _ = probe(capsys, "--evaluator", "vlm", "--config", str(path), "--json")
    result = json.loads(out)
    assert (
        code == 0
        and result["token_field"] == "max_tokens"
        and result["quirks"] == {"max_tokens_field": "max_tokens"}
    )
    assert any("ignores max_completion_tokens: generation is unbounded" in w for w in result["warnings"])


def test_the_probe_exits_1_with_the_servers_words_when_the_model_takes_no_images(
    tmp_path, capsys, monkeypatch
):
    monkeypatch.setenv(KEY_ENV, API_KEY)
    with in_thread(LlamaCpp(mmproj=False)) as server:
        code, out, _ = probe(capsys, "--evaluator", "vlm", "--config", str(probe_config(tmp_path, server)))
    assert code == 1
    assert "cannot run an episode: " in out and "image input is not supported" in out and "mmproj" in out
    assert "reachable: True" in out and "image_accepted: False" in out


@pytest.mark.parametrize(
    ("settings", "reachable", "words"),
    [
        pytest.param({}, True, "HTTP 401: Incorrect API key provided: sk-p********", id="wrong-key"),
        pytest.param(
            {"base_url": "http://127.0.0.1:9/v1"}, False, "connection failed", id="nobody-listening"
        ),
    ],
)
def test_the_probe_exits_1_when_the_endpoint_cannot_be_used(
    tmp_path, capsys, monkeypatch, settings, reachable, words
):
    monkeypatch.setenv(KEY_ENV, API_KEY)
    with in_thread(OpenAIChat(api_key="sk-another-key-0000")) as server:
        path = probe_config(tmp_path, server, **settings)
        code, out, err = probe(capsys, "--evaluator", "vlm", "--config", str(path), "--json")
    result = json.loads(out)
    assert code == 1 and not result["ok"] and words in result["reason"], result
    assert result["reachable"] is reachable and result["image_accepted"] is None
    assert API_KEY not in out + err


def test_the_probe_exits_2_for_bad_input(tmp_path, capsys, monkeypatch):
    with in_thread(OpenAIChat()) as server:
        path = str(probe_config(tmp_path, server))
        monkeypatch.delenv(KEY_ENV, raising=False)
        code, _, err = probe(capsys, "--evaluator", "vlm", "--config", path)
        assert code == 2 and f"environment variable {KEY_ENV} (api_key_env) is not set" in err
        monkeypatch.setenv(KEY_ENV, API_KEY)
        code, _, err = probe(capsys, "--evaluator", "oracle", "--config", path)
        assert code == 2 and "provider 'oracle' is not a VLM" in err
        code, _, err = probe(capsys, "--evaluator", "nosuch", "--config", path)
        assert code == 2 and "nosuch" in err and err.count("\n") == 1
        assert not server.seen  # bad input asks nothing


def test_ag_vlm_probe_runs_as_a_command(tmp_path):
    with in_thread(GLM4V()) as server:
        done = subprocess.run(
            [
                sys.executable,
                "-m",
                "services.cli",
                "vlm",
                "probe",
                "--evaluator",
                "vlm",
                "--config",
                str(probe_config(tmp_path, server)),
            ],
            capture_output=True,
            text=True,
            timeout=120,
            env=subprocess_env(**{KEY_ENV: API_KEY}),
            cwd=PROJECT_ROOT,
        )
    assert done.returncode == 0, done.stderr
    assert "can run an episode" in done.stdout and 'quirks = { image_format = "raw_base64" }' in done.stdout
    assert 'quirks.image_format switched from "data_url" to "raw_base64"' in done.stderr + done.stdout
