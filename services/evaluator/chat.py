"""An OpenAI-compatible Chat Completions client: request bodies from quirks, SDK-like retries, deadlines, cache.

    client = ChatClient(spec, api_key=os.environ.get(spec.api_key_env), cache=cache)
    result = await client.complete(messages, max_tokens=1024, schema=schema, schema_name="x",
                                   template_version="structured-v1", deadline=loop.time() + 60)
    await client.close()

``messages`` are provider-neutral: ``Message(role, parts)`` where a part is text or image bytes; the quirks decide
how images travel (a ``data:`` URL or GLM's bare base64, with or without ``detail``), whether a schema is sent
(``response_format.json_schema.schema``, strict), JSON mode only or nothing, and what the token limit is called.

Every call is bounded twice: httpx's timeouts bound connecting and each gap between bytes, and ``asyncio.timeout``
bounds the whole call (a server dripping one byte a second never trips a read timeout). Waiting for a concurrency
slot, the attempts and the waits between them all fit inside the caller's ``deadline``. ``CancelledError`` is never
caught: a cancelled caller cancels the HTTP call and its retries.

The API key lives in this object's request headers only: it is registered for log redaction, is never part of a
cache key or entry, and error messages carry the status and the server's (redacted) message, never headers.
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import logging
import random
import time
from dataclasses import dataclass, field
from typing import Any, Literal
from urllib.parse import urlsplit

import httpx

from services.evaluator import retry
from services.evaluator.cache import RESPONSE_FIELDS, ResponseCache, cache_key
from services.evaluator.config import OpenAIEvaluatorConfig
from shared.errors import CacheMiss, ProviderError
from shared.logging import redact, register_secret

log = logging.getLogger("ag.evaluator.chat")
ERROR_SNIPPET = 300


@dataclass(frozen=True)
class Part:
    text: str | None = None
    image: bytes | None = None


@dataclass(frozen=True)
class Message:
    role: Literal["system", "user", "assistant"]
    parts: tuple[Part, ...]

    @classmethod
    def text(cls, role: Literal["system", "user", "assistant"], text: str) -> Message:
        return cls(role, (Part(text=text),))


@dataclass
class ChatResult:
    content: str
    finish_reason: str | None
    refusal: str | None
    prompt_tokens: int
    completion_tokens: int
    cached: bool = False
    retries: int = 0
    latency_ms: float = 0.0
    key: str = ""


@dataclass
class ChatStats:
    calls: int = 0
    cached: int = 0
    retries: int = 0
    failures: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    last_error: str = ""
    statuses: dict[int, int] = field(default_factory=dict)


def _mime(data: bytes) -> str:
    if data.startswith(b"\x89PNG"):
        return "image/png"
    if data.startswith(b"\xff\xd8"):
        return "image/jpeg"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "image/webp"
    return "image/png"


def _snippet(text: str) -> str:
    text = " ".join(text.split())
    return redact(text[:ERROR_SNIPPET] + ("..." if len(text) > ERROR_SNIPPET else ""))


def _error_message(response: httpx.Response) -> str:
    try:
        data = response.json()
    except ValueError:
        return _snippet(response.text)
    if isinstance(data, dict):
        error = data.get("error")
        if isinstance(error, dict) and isinstance(error.get("message"), str):
            return _snippet(error["message"])
        if isinstance(error, str):
            return _snippet(error)
        if isinstance(data.get("message"), str):
            return _snippet(data["message"])
    return _snippet(response.text)


class ChatClient:
    def __init__(
        self,
        spec: OpenAIEvaluatorConfig,
        api_key: str | None,
        cache: ResponseCache | None = None,
        rng: random.Random | None = None,
    ) -> None:
        self.spec = spec
        self.cache = cache
        self.stats = ChatStats()
        self._rng = rng or random.Random()
        self._semaphore = asyncio.Semaphore(spec.max_concurrency)
        register_secret(api_key)
        headers = {"User-Agent": "antigrounding-evaluator", "Accept": "application/json"}
        if api_key:
            headers["Authorization"] = f"Bearer {api_key}"
        self._client = httpx.AsyncClient(
            headers=headers,
            timeout=httpx.Timeout(spec.call_timeout_s, connect=spec.connect_timeout_s),
            limits=httpx.Limits(
                max_connections=spec.max_concurrency, max_keepalive_connections=spec.max_concurrency
            ),
            follow_redirects=False,
        )
        parts = urlsplit(spec.chat_url)
        self._where = f"{parts.netloc}{parts.path}"

    async def close(self) -> None:
        await self._client.aclose()

    # ------------------------------------------------------------------------------------------- bodies
    def body(
        self,
        messages: list[Message],
        max_tokens: int,
        schema: dict[str, Any] | None,
        schema_name: str,
        image: Any = None,
    ) -> dict[str, Any]:
        """The request body as the quirks want it; ``image`` maps image bytes to what goes in the url field."""
        quirks = self.spec.quirks
        encode = image or self._image_url
        wire: list[dict[str, Any]] = []
        pending_system = ""
        for message in messages:
            if message.role == "system" and not quirks.system_role:
                pending_system += "".join(p.text or "" for p in message.parts) + "\n\n"
                continue
            content: list[dict[str, Any]] = []
            for part in message.parts:
                if part.image is not None:
                    url: dict[str, Any] = {"url": encode(part.image)}
                    if quirks.image_detail != "omit":
                        url["detail"] = quirks.image_detail
                    content.append({"type": "image_url", "image_url": url})
                else:
                    text = part.text or ""
                    if pending_system and message.role == "user":
                        text, pending_system = pending_system + text, ""
                    content.append({"type": "text", "text": text})
            if all(c["type"] == "text" for c in content):  # plain strings: what every server accepts
                wire.append({"role": message.role, "content": "".join(c["text"] for c in content)})
            else:
                wire.append({"role": message.role, "content": content})
        body: dict[str, Any] = {
            "model": self.spec.model,
            "messages": wire,
            quirks.max_tokens_field: max_tokens,
        }
        if quirks.send_temperature:
            body["temperature"] = self.spec.temperature
        if quirks.response_format == "json_schema" and schema is not None:
            body["response_format"] = {
                "type": "json_schema",
                "json_schema": {"name": schema_name, "schema": schema, "strict": True},
            }
        elif quirks.response_format == "json_object":
            body["response_format"] = {"type": "json_object"}
        for key, value in quirks.extra_body.items():
            body.setdefault(key, value)
        return body

    def _image_url(self, data: bytes) -> str:
        encoded = base64.b64encode(data).decode("ascii")
        if self.spec.quirks.image_format == "raw_base64":
            return encoded
        return f"data:{_mime(data)};base64,{encoded}"

    @staticmethod
    def _image_digest(data: bytes) -> str:
        return "sha256:" + hashlib.sha256(data).hexdigest()

    # ------------------------------------------------------------------------------------------ calling
    async def complete(
        self,
        messages: list[Message],
        *,
        max_tokens: int,
        schema: dict[str, Any] | None,
        schema_name: str,
        template_version: str,
        deadline: float,
    ) -> ChatResult:
        """One model answer (from the cache or the server). ``deadline`` is on the loop clock (``loop.time()``)."""
        keyed = self.body(messages, max_tokens, schema, schema_name, image=self._image_digest)
        key = cache_key(
            {
                "provider": self.spec.provider,
                "model": self.spec.model,
                "template": template_version,
                "body": keyed,
            }
        )
        if self.cache is not None and self.cache.reads:
            hit = self.cache.get(key)
            if hit is not None:
                self.stats.cached += 1
                fields = {name: hit[name] for name in RESPONSE_FIELDS}
                return ChatResult(**fields, cached=True, key=key)
            if self.cache.mode == "replay":
                raise CacheMiss(
                    f"evaluator {self.spec.name}: replay mode and no cached response for this request (key "
                    f"{key[:16]}..., model {self.spec.model}, template {template_version}) in "
                    f"{self.cache.directory}: record it first with cache = 'readwrite'"
                )
        result = await self._send(self.body(messages, max_tokens, schema, schema_name), deadline)
        result.key = key
        if self.cache is not None:
            self.cache.put(
                key,
                {
                    "provider": self.spec.provider,
                    "model": self.spec.model,
                    "template_version": template_version,
                    "request": keyed,
                },
                {
                    "content": result.content,
                    "finish_reason": result.finish_reason,
                    "refusal": result.refusal,
                    "prompt_tokens": result.prompt_tokens,
                    "completion_tokens": result.completion_tokens,
                },
            )
        return result

    async def _send(self, body: dict[str, Any], deadline: float) -> ChatResult:
        loop = asyncio.get_running_loop()
        failures = 0
        started = time.perf_counter()
        while True:
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise self._fail(
                    ProviderError(f"{self._where}: the answer's deadline passed", code="timeout")
                )
            headers: httpx.Headers | None = None
            try:
                async with asyncio.timeout(remaining):
                    await self._semaphore.acquire()
            except TimeoutError:
                raise self._fail(
                    ProviderError(
                        f"{self._where}: no free call slot (max_concurrency {self.spec.max_concurrency}) "
                        "before the answer's deadline",
                        code="timeout",
                    )
                ) from None
            try:
                budget = min(self.spec.call_timeout_s, deadline - loop.time())
                async with asyncio.timeout(budget):
                    response = await self._client.post(self.spec.chat_url, json=body)
            except TimeoutError:
                error = ProviderError(
                    f"{self._where}: no complete response within {budget:.1f} s", code="timeout"
                )
                retryable = True
            except httpx.TimeoutException as exc:
                error = ProviderError(f"{self._where}: {type(exc).__name__} (httpx timeout)", code="timeout")
                retryable = True
            except httpx.TransportError as exc:
                error = ProviderError(
                    f"{self._where}: connection failed: {type(exc).__name__}: {redact(str(exc))}"
                )
                retryable = True
            else:
                status = response.status_code
                self.stats.statuses[status] = self.stats.statuses.get(status, 0) + 1
                if status < 300:
                    result = self._result(response)
                    result.retries = failures
                    result.latency_ms = (time.perf_counter() - started) * 1000
                    self.stats.calls += 1
                    self.stats.retries += failures
                    self.stats.prompt_tokens += result.prompt_tokens
                    self.stats.completion_tokens += result.completion_tokens
                    return result
                headers = response.headers
                retryable = retry.should_retry(status, headers)
                error = ProviderError(f"{self._where}: HTTP {status}: {_error_message(response)}")
            finally:
                self._semaphore.release()
            failures += 1
            if not retryable:
                self.stats.retries += failures - 1
                raise self._fail(error)
            if failures > self.spec.max_retries:
                self.stats.retries += failures - 1
                raise self._fail(
                    ProviderError(f"{error.message} (gave up after {failures - 1} retries)", code=error.code)
                )
            delay = retry.retry_delay(failures, headers, self._rng)
            if loop.time() + delay >= deadline:
                self.stats.retries += failures - 1
                raise self._fail(
                    ProviderError(
                        f"{error.message} (a retry in {delay:.1f} s would pass the answer's deadline)",
                        code=error.code,
                    )
                )
            log.info("%s: %s; retry %d in %.2f s", self.spec.name, error.message, failures, delay)
            await asyncio.sleep(delay)

    def _fail(self, error: ProviderError) -> ProviderError:
        self.stats.failures += 1
        self.stats.last_error = error.message
        log.warning("evaluator %s: %s", self.spec.name, error.message)
        return error

    def _result(self, response: httpx.Response) -> ChatResult:
        """The answer of a 2xx response; a body that is not a Chat Completion is a ``ProviderError``."""
        try:
            data = response.json()
        except ValueError:
            raise self._fail(
                ProviderError(
                    f"{self._where}: malformed response body (not JSON): {_snippet(response.text)!r}"
                )
            ) from None
        if not isinstance(data, dict):
            raise self._fail(
                ProviderError(f"{self._where}: malformed response body: a JSON {type(data).__name__}")
            )
        choices = data.get("choices")
        if not isinstance(choices, list) or not choices or not isinstance(choices[0], dict):
            if "error" in data:
                raise self._fail(
                    ProviderError(f"{self._where}: error in a 2xx body: {_error_message(response)}")
                )
            raise self._fail(
                ProviderError(
                    f"{self._where}: malformed response body: no choices: {_snippet(response.text)!r}"
                )
            )
        choice = choices[0]
        message = choice.get("message")
        if not isinstance(message, dict):
            raise self._fail(
                ProviderError(f"{self._where}: malformed response body: choices[0] has no message")
            )
        content = message.get("content")
        if isinstance(content, list):  # some servers answer with content parts
            content = "".join(
                p.get("text", "") for p in content if isinstance(p, dict) and isinstance(p.get("text"), str)
            )
        elif not isinstance(content, str):
            content = ""
        refusal = message.get("refusal")
        finish = choice.get("finish_reason")
        usage = data.get("usage") if isinstance(data.get("usage"), dict) else {}
        return ChatResult(
            content=content,
            finish_reason=finish if isinstance(finish, str) else None,
            refusal=refusal if isinstance(refusal, str) and refusal.strip() else None,
            prompt_tokens=_count(usage.get("prompt_tokens")),
            completion_tokens=_count(usage.get("completion_tokens")),
        )


def _count(value: Any) -> int:
    return value if isinstance(value, int) and not isinstance(value, bool) and value >= 0 else 0
