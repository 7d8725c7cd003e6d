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

from services.evaluator import adapt, ratelimit, retry
from services.evaluator.cache import RESPONSE_FIELDS, ResponseCache, cache_key
from shared.errors import CacheMiss, ProviderError
from shared.logging import redact, register_secret
from shared.settings.evaluator import OpenAIEvaluatorConfig, Quirks

log = logging.getLogger("ag.evaluator.chat")
ERROR_SNIPPET = 300
# Every quirk can be switched once (the response format twice): a question is asked at most this often more.
MAX_ADAPTATIONS = len(Quirks.model_fields) + 1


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
    adapted: dict[str, Any] = field(default_factory=dict)  # the quirks switched (adapt.py) when it was asked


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


class Refused(ProviderError):
    """A 400/422 answer: the server's words about the request, which ``adapt`` may turn into a quirk."""

    def __init__(self, message: str, refusal: adapt.Refusal) -> None:
        super().__init__(message)
        self.refusal = refusal


class ChatClient:
    """One evaluator's HTTP client. ``quirks`` starts as the configured ones and changes only by an adaptation
    (``adapt.py``): a server's refusal of a parameter it names switches the quirk once, for this client's
    lifetime, never one the config sets (``model_fields_set``), never back to a value already refused."""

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
        self.limiter = ratelimit.RateLimiter(spec.requests_per_minute, spec.tokens_per_minute, spec.name)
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
        self.quirks: Quirks = spec.quirks
        self.adaptations: dict[str, adapt.Adaptation] = {}
        self._explicit = frozenset(spec.quirks.model_fields_set)
        self._held: dict[str, list[Any]] = {k: [getattr(spec.quirks, k)] for k in Quirks.model_fields}
        if cache is not None and cache.mode == "replay":
            self._adopt_recorded()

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
        quirks: Quirks | None = None,
    ) -> dict[str, Any]:
        """The request body as the quirks (default: the client's own) want it; ``image`` maps image bytes to what
        goes in the url field."""
        quirks = quirks or self.quirks
        encode = image or (lambda data: self._image_url(data, quirks))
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
                "json_schema": {
                    "name": schema_name,
                    "schema": schema if quirks.schema_bounds else adapt.strip_bounds(schema),
                    "strict": True,
                },
            }
        elif quirks.response_format == "json_object":
            body["response_format"] = {"type": "json_object"}
        for key, value in quirks.extra_body.items():
            body.setdefault(key, value)
        return body

    @staticmethod
    def _image_url(data: bytes, quirks: Quirks) -> str:
        encoded = base64.b64encode(data).decode("ascii")
        if quirks.image_format == "raw_base64":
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
        """One model answer (from the cache or the server). ``deadline`` is on the loop clock (``loop.time()``).

        A refusal that names a parameter switches its quirk (``_adapt``) and the question is asked again, looked
        up in the cache first under the body it now has: the cache key is always the body as sent."""
        for _ in range(MAX_ADAPTATIONS + 1):
            quirks = self.quirks
            keyed = self.body(
                messages, max_tokens, schema, schema_name, image=self._image_digest, quirks=quirks
            )
            key = cache_key(
                {
                    "provider": self.spec.provider,
                    "model": self.spec.model,
                    "template": template_version,
                    "body": keyed,
                }
            )
            adapted = self.adapted(quirks)
            if self.cache is not None and self.cache.reads:
                hit = self.cache.get(key)
                if hit is not None:
                    self.stats.cached += 1
                    fields = {name: hit[name] for name in RESPONSE_FIELDS}
                    return ChatResult(**fields, cached=True, key=key, adapted=adapted)
                if self.cache.mode == "replay":
                    recorded = f"; with the recorded adaptations {adapted}" if adapted else ""
                    raise CacheMiss(
                        f"evaluator {self.spec.name}: replay mode and no cached response for this request (key "
                        f"{key[:16]}..., model {self.spec.model}, template {template_version}{recorded}) in "
                        f"{self.cache.directory}: record it first with cache = 'readwrite'"
                    )
            body = self.body(messages, max_tokens, schema, schema_name, quirks=quirks)
            try:
                result = await self._send(body, deadline)
            except Refused as refused:
                if not self._adapt(refused, body, quirks):
                    raise self._fail(refused) from None
                continue
            result.key, result.adapted = key, adapted
            if self.cache is not None:
                self.cache.put(
                    key,
                    {
                        "provider": self.spec.provider,
                        "model": self.spec.model,
                        "template_version": template_version,
                        "request": keyed,
                        "adapted": adapted,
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
        raise self._fail(ProviderError(f"{self._where}: still refused after {MAX_ADAPTATIONS} adaptations"))

    # ------------------------------------------------------------------------------------------ adapting
    def adapted(self, quirks: Quirks | None = None) -> dict[str, Any]:
        """The quirks that differ from the configured ones (``quirks``: default the client's own now)."""
        quirks = quirks or self.quirks
        return {
            name: getattr(quirks, name)
            for name in Quirks.model_fields
            if getattr(quirks, name) != getattr(self.spec.quirks, name)
        }

    def _adapt(self, refused: Refused, body: dict[str, Any], quirks: Quirks) -> bool:
        """Switch the quirk ``refused`` names in ``body`` (asked with ``quirks``); False: ask no more."""
        proposal = adapt.propose(refused.refusal, body, quirks)
        if proposal is None:
            return False
        name, new = proposal
        if getattr(self.quirks, name) != getattr(quirks, name):
            return (
                True  # a concurrent call was refused the same way and switched it already: ask as it is now
            )
        old = getattr(quirks, name)
        if name in self._explicit:
            refused.message += (
                f" (the server refuses what quirks.{name} = {adapt.toml_value(old)} sends; it is set in the "
                "config, so it is kept)"
            )
            return False
        if new in self._held[name]:
            return False  # never back to a value this server refused already
        self._held[name].append(new)
        self.quirks = self.quirks.model_copy(update={name: new})
        why = f"HTTP {refused.refusal.status}: {_snippet(refused.refusal.message)}"
        first = self.adaptations.get(name)
        self.adaptations[name] = adapt.Adaptation(name, first.old if first else old, new, why)
        log.warning(
            "evaluator %s: quirks.%s switched from %s to %s for this worker's lifetime (set it in the config to "
            "choose): %s answered %s",
            self.spec.name,
            name,
            adapt.toml_value(old),
            adapt.toml_value(new),
            self._where,
            why,
        )
        if self.cache is not None:
            self.cache.record_adaptations(
                self._note_key(),
                {
                    "provider": self.spec.provider,
                    "model": self.spec.model,
                    "adapted": self.adapted(),
                    "why": {n: a.why for n, a in self.adaptations.items()},
                },
            )
        return True

    def _note_key(self) -> str:
        """Where the adaptations of this model under these configured quirks are recorded with the cache."""
        return cache_key(
            {
                "provider": self.spec.provider,
                "model": self.spec.model,
                "quirks": self.spec.quirks.model_dump(mode="json"),
                "explicit": sorted(self._explicit),
            }
        )

    def _adopt_recorded(self) -> None:
        """Replay asks what the recording run asked: with the adaptations it made (recorded with the cache)."""
        assert self.cache is not None
        note = self.cache.adaptations(self._note_key())
        if not note:
            return
        update = {k: v for k, v in note.items() if k in Quirks.model_fields and k not in self._explicit}
        try:
            self.quirks = Quirks.model_validate({**self.spec.quirks.model_dump(), **update})
        except ValueError as exc:
            log.warning(
                "evaluator %s: recorded adaptations %s unusable (%s): ignored", self.spec.name, note, exc
            )
            return
        log.info("evaluator %s: replaying with the recorded adaptations %s", self.spec.name, self.adapted())

    async def _send(self, body: dict[str, Any], deadline: float) -> ChatResult:
        loop = asyncio.get_running_loop()
        estimate = ratelimit.estimate_tokens(
            body, body.get("max_completion_tokens", body.get("max_tokens", 0))
        )
        failures = 0
        started = time.perf_counter()
        while True:
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise self._fail(
                    ProviderError(f"{self._where}: the answer's deadline passed", code="timeout")
                )
            headers: httpx.Headers | None = None
            try:  # within the rates first: a call waiting for room holds no connection
                slot = await self.limiter.acquire(estimate, deadline)
            except ProviderError as exc:
                raise self._fail(exc) from None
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
                    self.limiter.settle(slot, result.prompt_tokens + result.completion_tokens)
                    result.retries = failures
                    result.latency_ms = (time.perf_counter() - started) * 1000
                    self.stats.calls += 1
                    self.stats.retries += failures
                    self.stats.prompt_tokens += result.prompt_tokens
                    self.stats.completion_tokens += result.completion_tokens
                    return result
                headers = response.headers
                retryable = retry.should_retry(status, headers)
                asked = retry.retry_after(headers)
                if status == 429 and asked is not None and 0 < asked <= retry.MAX_RETRY_AFTER_S:
                    self.limiter.pause(asked)  # the server said when it takes this worker's requests again
                message = f"{self._where}: HTTP {status}: {_error_message(response)}"
                error = (
                    Refused(message, adapt.Refusal.parse(status, redact(response.text)))
                    if status in adapt.ADAPTABLE_STATUSES
                    else ProviderError(message)
                )
            finally:
                self._semaphore.release()
            self.limiter.settle(slot, 0)  # no answer: no tokens spent
            failures += 1
            if not retryable:
                self.stats.retries += failures - 1
                if isinstance(error, Refused):
                    raise error  # the caller adapts to it, or fails it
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
