"""Which quirk to switch when a server refuses a parameter the client sent, read from the server's own words.

A 400 (or 422) that names something the request carried is a statement about this server, not about the question:
asking again unchanged gets the same answer. The rules below map the refusals of the servers in
``docs/vlm-apis.md`` to the one quirk that removes the refused parameter, in this order:

- ``schema_bounds`` -> false: OpenAI's "'minimum' is not permitted", vLLM's xgrammar "The provided JSON schema
  contains features not supported by xgrammar." (older vLLM: ``minItems``/``maxItems``, before that the numeric
  ranges);
- ``response_format`` json_schema -> json_object -> none: llama.cpp's "response_format type must be one of ...",
  a server naming ``response_format``/``json_schema``;
- ``max_tokens_field`` -> the other field: OpenAI reasoning models' "Unsupported parameter: 'max_tokens' is not
  supported with this model. Use 'max_completion_tokens' instead.";
- ``send_temperature`` -> false: their "Unsupported value: 'temperature' does not support 0.0 with this model.";
- ``system_role`` -> false: o1-mini's "'messages[0].role' does not support 'system'", chat templates' "System role
  not supported";
- ``image_detail`` -> omit: a refusal naming ``detail``;
- ``image_format`` data_url <-> raw_base64: GLM-4V's "图片输入格式/解析错误" ("image input format/parse error") to a
  data URL, vLLM's "The URL must be either a HTTP, data or file URL." and Ollama's "invalid image input" to bare
  base64.

A rule fires only when the request carried what it switches (a server that names ``temperature`` in a request
without one says something else), and the first rule that fires wins: the schema keywords before the
``response_format`` they sit in. A server saying it cannot take images at all ("image input is not supported") is
no quirk: :func:`no_images` tells that apart so the caller says so instead of switching the image encoding.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from shared.settings.evaluator import Quirks

ADAPTABLE_STATUSES = frozenset({400, 422})
BOUND_KEYWORDS = ("minimum", "maximum", "minItems", "maxItems")
# A schema keyword the server quotes, or names in a sentence about the schema ("maximum context length" is not one).
_BOUND = re.compile(r"['\"`](minimum|maximum|minItems|maxItems)['\"`]")
_BOUND_WORD = re.compile(r"\b(minimum|maximum|minItems|maxItems)\b")
_SCHEMA_FEATURES = re.compile(
    r"schema[^.]*\b(not supported|unsupported|not permitted|not allowed)|(not supported|unsupported)[^.]*schema",
    re.I,
)
_RESPONSE_FORMAT = re.compile(
    r"response_format|json_schema|json_object|structured output|guided[_ ]decoding|grammar", re.I
)
_SYSTEM = re.compile(
    r"role 'system'|'system' role|system role|does not support 'system'|system messages? (is |are )?not "
    r"(supported|allowed)|roles must alternate",
    re.I,
)
# Refusals about the request's size, the account or the rate are no parameter of it.
_NOT_A_PARAMETER = re.compile(
    r"context[ _]length|maximum context|too many tokens|too long|rate limit|quota|insufficient|billing", re.I
)
_IMAGE = re.compile(r"image|图片|base64|data url|data uri|\burl\b", re.I)
_NO_IMAGES = re.compile(
    r"(image input|images?|vision|multimodal)[^.]*\b(not supported|unsupported|not enabled|does not support)|"
    r"missing data required for image input|does not support (image|vision|multimodal)|not a multimodal model|mmproj",
    re.I,
)


@dataclass(frozen=True)
class Refusal:
    """A server's error answer: its status and, where its body says so, the message, the parameter and the code."""

    status: int
    message: str
    param: str | None = None
    code: str | None = None

    @classmethod
    def parse(cls, status: int, text: str) -> Refusal:
        """OpenAI's and vLLM's ``{"error": {...}}``, vLLM's older flat ``{"object": "error", "message": ...}``,
        Ollama's ``{"error": "..."}``, FastAPI's ``{"detail": [{"loc": [...], "msg": ...}]}`` or plain text."""
        try:
            data = json.loads(text)
        except ValueError:
            return cls(status, " ".join(text.split()))
        if not isinstance(data, dict):
            return cls(status, " ".join(text.split()))
        error = data.get("error")
        if isinstance(error, dict):
            return cls(
                status,
                _text(error.get("message")) or text,
                _text(error.get("param")),
                _text(error.get("code")),
            )
        if isinstance(error, str):
            return cls(status, error)
        detail = data.get("detail")
        if isinstance(detail, list) and detail and all(isinstance(d, dict) for d in detail):
            places = [".".join(str(p) for p in d.get("loc", []) if p != "body") for d in detail]
            message = "; ".join(
                f"{place}: {_text(d.get('msg'))}" for place, d in zip(places, detail, strict=True)
            )
            return cls(status, message, places[0] or None)
        if isinstance(detail, str):
            return cls(status, detail)
        if isinstance(data.get("message"), str):
            return cls(status, data["message"], _text(data.get("param")), _text(data.get("code")))
        return cls(status, " ".join(text.split()))

    @property
    def words(self) -> str:
        """Everything the server said, for matching: the message, the parameter and the code."""
        return " ".join(part for part in (self.message, self.param or "", self.code or "") if part)


def _text(value: Any) -> str | None:
    return None if value is None else str(value)


@dataclass(frozen=True)
class Adaptation:
    """One quirk switched because a server refused what it sent."""

    quirk: str
    old: Any
    new: Any
    why: str  # the server's words, as it said them (already redacted by the caller)

    @property
    def setting(self) -> str:
        return f"{self.quirk} = {toml_value(self.new)}"


def toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return json.dumps(value)


# ------------------------------------------------------------------------------------- what was sent
def _images(body: dict[str, Any]) -> list[dict[str, Any]]:
    return [
        part["image_url"]
        for message in body.get("messages", [])
        if isinstance(message.get("content"), list)
        for part in message["content"]
        if isinstance(part, dict) and part.get("type") == "image_url"
    ]


def _schema(body: dict[str, Any]) -> dict[str, Any] | None:
    response_format = body.get("response_format")
    if not isinstance(response_format, dict):
        return None
    schema = response_format.get("json_schema", {}).get("schema")
    return schema if isinstance(schema, dict) else None


def has_bounds(node: Any) -> bool:
    if isinstance(node, dict):
        return any(k in node for k in BOUND_KEYWORDS) or any(has_bounds(v) for v in node.values())
    if isinstance(node, list):
        return any(has_bounds(v) for v in node)
    return False


def strip_bounds(node: Any) -> Any:
    """The schema without ``minimum``/``maximum``/``minItems``/``maxItems`` (a copy; the answer is still checked
    against the ranges by ``parsing``)."""
    if isinstance(node, dict):
        return {k: strip_bounds(v) for k, v in node.items() if k not in BOUND_KEYWORDS}
    if isinstance(node, list):
        return [strip_bounds(v) for v in node]
    return node


def _named(refusal: Refusal, name: str) -> bool:
    """The refusal names ``name`` as a parameter (its ``param`` field, or the word itself in the message)."""
    if refusal.param is not None and (refusal.param == name or refusal.param.endswith("." + name)):
        return True
    return re.search(rf"(?<![\w.]){re.escape(name)}(?![\w])", refusal.message) is not None


# ---------------------------------------------------------------------------------------------- rules
@dataclass(frozen=True)
class Rule:
    quirk: str
    sent: Callable[[dict[str, Any], Quirks], bool]  # the request carried what this rule would take away
    named: Callable[[Refusal, Quirks], bool]  # the server's words are about it
    switch: Callable[[Quirks], Any]  # the quirk's new value


def _token_field(quirks: Quirks) -> str:
    return "max_completion_tokens" if quirks.max_tokens_field == "max_tokens" else "max_tokens"


def _next_format(quirks: Quirks) -> str:
    return "json_object" if quirks.response_format == "json_schema" else "none"


def _image_refused(refusal: Refusal, _quirks: Quirks) -> bool:
    return bool(_IMAGE.search(refusal.words)) and not no_images(refusal)


RULES: tuple[Rule, ...] = (
    Rule(
        "schema_bounds",
        lambda body, q: q.schema_bounds and has_bounds(_schema(body)),
        lambda r, q: bool(
            _BOUND.search(r.message)
            or (_BOUND_WORD.search(r.message) and "schema" in r.message.lower())
            or _SCHEMA_FEATURES.search(r.message)
        ),
        lambda q: False,
    ),
    Rule(
        "response_format",
        lambda body, q: "response_format" in body,
        lambda r, q: bool(_RESPONSE_FORMAT.search(r.words) or _SCHEMA_FEATURES.search(r.message)),
        _next_format,
    ),
    Rule(
        "max_tokens_field",
        lambda body, q: q.max_tokens_field in body,
        lambda r, q: _named(r, q.max_tokens_field),
        _token_field,
    ),
    Rule(
        "send_temperature",
        lambda body, q: "temperature" in body,
        lambda r, q: _named(r, "temperature"),
        lambda q: False,
    ),
    Rule(
        "system_role",
        lambda body, q: any(m.get("role") == "system" for m in body.get("messages", [])),
        lambda r, q: (
            bool(_SYSTEM.search(r.message))
            or (r.param is not None and r.param.endswith(".role") and "system" in r.message)
        ),
        lambda q: False,
    ),
    Rule(
        "image_detail",
        lambda body, q: any("detail" in image for image in _images(body)),
        lambda r, q: _named(r, "detail"),
        lambda q: "omit",
    ),
    Rule(
        "image_format",
        lambda body, q: bool(_images(body)),
        _image_refused,
        lambda q: "data_url" if q.image_format == "raw_base64" else "raw_base64",
    ),
)


def no_images(refusal: Refusal) -> bool:
    """The server (or the model behind it) takes no images at all: no encoding of them will do."""
    return bool(_NO_IMAGES.search(refusal.words))


def propose(refusal: Refusal, body: dict[str, Any], quirks: Quirks) -> tuple[str, Any] | None:
    """The quirk to switch (and its new value) that removes what ``refusal`` names from ``body``, or None."""
    if refusal.status not in ADAPTABLE_STATUSES or _NOT_A_PARAMETER.search(refusal.words):
        return None
    for rule in RULES:
        if rule.sent(body, quirks) and rule.named(refusal, quirks):
            return rule.quirk, rule.switch(quirks)
    return None
