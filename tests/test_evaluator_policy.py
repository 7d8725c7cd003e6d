"""The evaluator's pure policies: the SDK retry rules, the cache key and store, template loading, the config union
and the example evaluator tables shipped (commented out) in configs/default.toml."""

from __future__ import annotations

import email.utils
import json
import random
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from services.evaluator import prompts, retry
from services.evaluator.cache import ResponseCache, cache_key
from shared import tasks
from shared.config import PROJECT_ROOT, read_toml, validate
from shared.errors import ConfigError
from shared.messages import AssessRequest, Segment
from shared.settings.evaluator import OpenAIEvaluatorConfig, PriceTable
from shared.settings.project import ProjectConfig

PROMPTS = PROJECT_ROOT / "configs" / "prompts"


# ------------------------------------------------------------------------------------------------ retry
@pytest.mark.parametrize(
    ("status", "headers", "expected"),
    [
        *[pytest.param(s, {}, True, id=str(s)) for s in (408, 409, 429, 500, 502, 503, 504, 529)],
        *[pytest.param(s, {}, False, id=str(s)) for s in (400, 401, 403, 404, 422)],
        pytest.param(404, {"x-should-retry": "true"}, True, id="header-forces-retry"),
        pytest.param(503, {"X-Should-Retry": "false"}, False, id="header-forbids-retry"),
        pytest.param(401, {"x-should-retry": "true"}, False, id="auth-never"),
        pytest.param(422, {"x-should-retry": "true"}, False, id="unprocessable-never"),
    ],
)
def test_which_statuses_are_retried(status, headers, expected):
    assert retry.should_retry(status, headers) is expected


def test_the_server_asked_wait_is_honoured_within_two_minutes():
    rng = random.Random(0)
    assert retry.retry_delay(1, {"retry-after-ms": "250"}, rng) == pytest.approx(0.25)
    assert retry.retry_delay(1, {"retry-after-ms": "250", "retry-after": "9"}, rng) == pytest.approx(0.25)
    assert retry.retry_delay(1, {"retry-after": "3"}, rng) == 3.0
    assert retry.retry_delay(1, {"retry-after": "120"}, rng) == 120.0
    soon = email.utils.formatdate(time.time() + 6, usegmt=True)
    assert 4.0 <= retry.retry_delay(1, {"retry-after": soon}, rng) <= 6.5
    for unusable in ("600", "0", "-2", "soon", email.utils.formatdate(time.time() - 60, usegmt=True)):
        assert 0.375 <= retry.retry_delay(1, {"retry-after": unusable}, rng) <= 0.5, unusable


def test_backoff_doubles_from_half_a_second_with_jitter_and_caps_at_eight():
    rng = random.Random(1)
    for failures, base in ((1, 0.5), (2, 1.0), (3, 2.0), (4, 4.0), (5, 8.0), (12, 8.0)):
        delays = [retry.retry_delay(failures, None, rng) for _ in range(200)]
        assert base * 0.75 <= min(delays) and max(delays) <= base
        assert max(delays) - min(delays) > 0.15 * base  # jittered, not constant


# ------------------------------------------------------------------------------------------------ cache
def test_the_cache_key_covers_every_input_and_the_store_round_trips(tmp_path):
    material = {"provider": "openai", "model": "m", "template": "structured-v1", "body": {"messages": ["a"]}}
    key = cache_key(material)
    assert key == cache_key(json.loads(json.dumps(material)))  # canonical: key order and copies do not matter
    for field, value in (("model", "m2"), ("template", "structured-v2"), ("body", {"messages": ["b"]})):
        assert cache_key({**material, field: value}) != key
    cache = ResponseCache(tmp_path, "readwrite")
    assert cache.get(key) is None
    response = {
        "content": "{}",
        "finish_reason": "stop",
        "refusal": None,
        "prompt_tokens": 3,
        "completion_tokens": 4,
    }
    cache.put(key, {"model": "m"}, response)
    assert cache.get(key) == response
    assert not list(tmp_path.rglob(".tmp-*"))
    ResponseCache(tmp_path, "replay").put(cache_key({"other": 1}), {}, response)  # replay never writes
    assert len(list(tmp_path.rglob("*.json"))) == 1


@pytest.mark.parametrize(
    "text",
    [
        pytest.param("{not json", id="not-json"),
        pytest.param('{"format": 99, "response": {}}', id="other-format"),
        pytest.param('{"format": 1, "key": "elsewhere", "response": {"content": "x"}}', id="wrong-key"),
        pytest.param('{"format": 1, "key": "K", "response": {"content": 5}}', id="wrong-types"),
        pytest.param("[1, 2]", id="not-an-object"),
    ],
)
def test_a_corrupt_cache_entry_is_a_miss_not_an_exception(tmp_path, text):
    key = "K" + "0" * 63
    cache = ResponseCache(tmp_path, "replay")
    cache.path(key).parent.mkdir(parents=True)
    cache.path(key).write_text(text.replace('"K"', f'"{key}"'))
    assert cache.get(key) is None and cache.misses == 1


# -------------------------------------------------------------------------------------------- templates
@pytest.mark.parametrize("kind", ["structured", "holistic", "pivot"])
def test_the_shipped_templates_load_and_render_both_request_shapes(kind):
    template = prompts.load_template(PROMPTS, f"{kind}-v1", kind)
    assert template.version == f"{kind}-v1"
    expectation = prompts.Expectation(prompt=kind, kind="assess", views=(2, 6), ids=(1, 4))
    form = prompts.answer_format(expectation)
    assert '"view": 2' in form and '"view": 6' in form
    if kind != "pivot":
        assert '"id": 4' in form
    schema = prompts.answer_schema(expectation, bounds=False)
    assert "minimum" not in json.dumps(schema) and "minItems" not in json.dumps(schema)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        pytest.param(
            lambda d: d.update(version="structured-v9"),
            "version: 'structured-v9' must equal the file name",
            id="version",
        ),
        pytest.param(lambda d: d.update(prompt="pivot"), "this template answers 'pivot'", id="prompt"),
        pytest.param(
            lambda d: d.update(view=d["view"] + " $colour_map"),
            "view: unknown placeholders ['colour_map']",
            id="placeholder",
        ),
        pytest.param(
            lambda d: d.update(assess=d["assess"].replace("$format", "")),
            "assess: must contain $format",
            id="no-format",
        ),
        pytest.param(lambda d: d.update(reask="try again"), "reask: must contain $errors", id="no-errors"),
        pytest.param(
            lambda d: d.update(system="costs $ 5"), "a '$' that starts no placeholder", id="bare-dollar"
        ),
        pytest.param(lambda d: d.pop("reask"), "reask: a non-empty string is required", id="missing-key"),
        pytest.param(lambda d: d.update(notes="x"), "unknown keys ['notes']", id="extra-key"),
    ],
)
def test_a_broken_template_file_is_refused_naming_the_file_and_key(tmp_path, edit, message):
    data = read_toml(PROMPTS / "structured-v1.toml")
    edit(data)
    version = "structured-v1"
    lines = [f"{key} = {json.dumps(value)}" for key, value in data.items()]
    (tmp_path / f"{version}.toml").write_text("\n".join(lines))
    with pytest.raises(ConfigError) as caught:
        prompts.load_template(tmp_path, version, "structured")
    assert str(tmp_path / f"{version}.toml") in str(caught.value) and message in str(caught.value)


def test_a_missing_template_file_is_a_config_error():
    with pytest.raises(ConfigError, match="config file not found"):
        prompts.load_template(PROMPTS, "structured-v0", "structured")


# ----------------------------------------------------------------------------------------------- config
def _project(*tables: dict) -> ProjectConfig:
    return validate(ProjectConfig, {"evaluators": list(tables)}, "test.toml")


def test_gemini_compatibility_root_joins_with_or_without_its_trailing_slash():
    for base in (
        "https://generativelanguage.googleapis.com/v1beta/openai/",
        "https://generativelanguage.googleapis.com/v1beta/openai",
    ):
        spec = OpenAIEvaluatorConfig(name="g", provider="openai", base_url=base, model="gemini-2.5-flash")
        assert spec.chat_url == "https://generativelanguage.googleapis.com/v1beta/openai/chat/completions"


@pytest.mark.parametrize(
    ("table", "message"),
    [
        pytest.param(
            {"name": "x", "provider": "gpt"},
            "evaluators.0.provider: Value error, expected 'oracle' or 'openai', got 'gpt'",
            id="unknown-provider",
        ),
        pytest.param({"name": "x"}, "evaluators.0.provider: Value error, missing", id="no-provider"),
        pytest.param(
            {"name": "x", "provider": "openai", "model": "m"},
            "evaluators.0.openai.base_url: Field required",
            id="no-url",
        ),
        pytest.param(
            {"name": "x", "provider": "openai", "model": "m", "base_url": "api.openai.com"},
            "is not an http(s) URL",
            id="bad-url",
        ),
        pytest.param(
            {"name": "x", "provider": "openai", "model": "m", "base_url": "https://h/v1?key=abc"},
            "base_url takes no query",
            id="key-in-url",
        ),
        pytest.param(
            {"name": "x", "provider": "openai", "model": "m", "base_url": "https://h/v1", "api_key": "sk-1"},
            "evaluators.0.openai.api_key: unknown key",
            id="key-in-file",
        ),
        pytest.param(
            {
                "name": "x",
                "provider": "openai",
                "model": "m",
                "base_url": "https://h/v1",
                "timeout_s": 5,
                "call_timeout_s": 9,
            },
            "call_timeout_s 9.0 exceeds timeout_s 5.0",
            id="call-longer-than-answer",
        ),
        pytest.param(
            {
                "name": "x",
                "provider": "openai",
                "model": "m",
                "base_url": "https://h/v1",
                "quirks": {"image_format": "jpeg"},
            },
            "evaluators.0.openai.quirks.image_format",
            id="bad-quirk",
        ),
        pytest.param(
            {"name": "x", "provider": "oracle", "noise": -1}, "evaluators.0.oracle.noise", id="oracle-field"
        ),
    ],
)
def test_evaluator_tables_are_validated_with_errors_naming_the_key(table, message):
    with pytest.raises(ConfigError) as caught:
        _project(table)
    assert message in str(caught.value), str(caught.value)


def test_the_price_table_gives_the_cost_of_a_call():
    price = PriceTable(prompt_usd_per_mtok=0.3, completion_usd_per_mtok=2.5)
    assert price.cost(1_000_000, 0) == pytest.approx(0.3)
    assert price.cost(2000, 400) == pytest.approx(2000 * 0.3e-6 + 400 * 2.5e-6)


def test_the_example_evaluators_in_the_default_config_are_valid():
    text = (PROJECT_ROOT / "configs" / "default.toml").read_text()
    block = text.split("# --- example evaluators\n", 1)[1].split("# --- end of example evaluators", 1)[0]
    uncommented = "\n".join(
        line[2:] if line.startswith("# ") else line.lstrip("#") for line in block.splitlines()
    )
    path = Path("default.toml (examples)")
    tables = tomllib.loads(uncommented)["evaluators"]
    project = validate(
        ProjectConfig, {"evaluators": [{"name": "oracle", "provider": "oracle"}, *tables]}, str(path)
    )
    names = [e.name for e in project.evaluators]
    assert names == ["oracle", "gemini", "glm", "hunyuan", "local"]
    by_name = {e.name: e for e in project.evaluators}
    assert by_name["glm"].quirks.image_format == "raw_base64"
    assert by_name["hunyuan"].quirks.response_format == "none"
    assert by_name["gemini"].chat_url.endswith("/v1beta/openai/chat/completions")
    # The default file itself still runs the oracle alone.
    assert [
        e.provider
        for e in validate(ProjectConfig, read_toml(PROJECT_ROOT / "configs" / "default.toml"), "d").evaluators
    ] == ["oracle"]


def _question(task_name: str, stage: int, kind: str = "structured") -> AssessRequest:
    task = tasks.load_task(task_name)
    scene = task.reset(0)
    segment = Segment(id=3, waypoints=np.zeros((2, 3)), orientations=np.tile([0, 0, 0, 1.0], (2, 1)))
    return AssessRequest(
        episode_id="e", step=0, version=1, kind="assess", prompt=kind, task=task.context(stage, scene),
        segments=[segment], views=[1, 4],
    )  # fmt: skip


@pytest.mark.parametrize("kind", ["structured", "holistic", "pivot"])
def test_the_prompt_names_every_set_of_mark_number_and_asks_an_orientation_stage_for_its_relation(kind):
    template = prompts.load_template(PROMPTS, f"{kind}-v2", kind)
    # waste_sorting's bins, tissue pack and toothpaste are numbered 1-4 in the views: the prompt says which is which.
    plain = prompts.render(template, _question("waste_sorting", 0, kind))
    for number, _, label in tasks.load_task("waste_sorting").reset(0).marks():
        assert f"- {number}: {label}" in plain.user
    assert "orientation" not in json.dumps(plain.schema) and "orientation-sensitive" not in plain.user
    # sponge_stacking's place stage is orientation-sensitive: every view entry must carry the relation.
    oriented = prompts.render(template, _question("sponge_stacking", 1, kind))
    assert (
        "yellow sponge" in oriented.user
        and "blue sponge" in oriented.user
        and '"object_axis"' in oriented.user
    )
    view = oriented.schema["properties"]["views"]["items"]
    assert "orientation" in view["required"]
    assert view["properties"]["orientation"]["properties"]["object_axis"]["enum"] == ["+x", "-x", "+y", "-y"]
    tilted = prompts.render(template, _question("water_pouring", 2, kind))
    pour = tilted.schema["properties"]["views"]["items"]["properties"]["orientation"]
    assert pour["required"] == ["tilt_deg"] and pour["properties"]["tilt_deg"]["maximum"] == 180
    assert '"tilt_deg"' in tilted.user and "steel bowl" in tilted.user
    # Without marks drawn the prompt says no numbers are drawn, rather than naming some.
    bare = _question("waste_sorting", 0, kind)
    bare = bare.model_copy(update={"task": bare.task.model_copy(update={"marks": []})})
    assert "No object numbers are drawn." in prompts.render(template, bare).user
