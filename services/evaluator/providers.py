"""The providers behind an evaluator worker: the oracle (privileged state) and any OpenAI-compatible VLM.

Both answer an ``AssessRequest`` with an ``AssessReply`` in the same schema. The VLM provider runs the chain of
``docs/vlm-apis.md`` for every question:

1. render the versioned template (``prompts``) and ask, with the strict schema where the server takes one;
2. an answer cut off at the token limit (``finish_reason == "length"``) is asked again with ``max_tokens_retry``;
3. a refusal (the ``refusal`` field, ``finish_reason == "content_filter"`` or a prose apology) marks every view
   invalid with the refusal as the reason: asking again does not help;
4. the text is parsed, repaired and validated (``parsing``); when a view or the signals are unusable and
   ``reask`` is on, the model is asked once more in the same conversation with the validation errors;
5. per view the re-ask's usable entry wins, else the first answer's; a view unusable in both is
   ``ViewAssessment(valid=False, reason=...)`` and fusion goes on without it.

A call that gets no model answer at all (HTTP errors after the retries, the deadline, a malformed body, a replay
miss) is a ``ProviderError`` and reaches fusion as an error reply with its code; an answer already in hand is
never thrown away because a follow-up call failed.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from typing import Any, Protocol

from services.evaluator import adapt, completion_prompt, parsing, prompts
from services.evaluator.cache import ResponseCache
from services.evaluator.chat import ChatClient, ChatResult, Message, Part
from services.evaluator.completion import judge_completion
from services.evaluator.oracle import TEMPLATE_VERSION as ORACLE_TEMPLATE_VERSION
from services.evaluator.oracle import Oracle
from shared import tasks
from shared.bus import Bus
from shared.cameras import ViewSpec
from shared.config import resolve_path
from shared.errors import CacheMiss, ConfigError, ProviderError, StateError
from shared.inset import InsetSpec
from shared.logging import redact
from shared.messages import (
    PROMPT_KINDS,
    AssessReply,
    AssessRequest,
    SceneSpec,
    Signals,
    TwinState,
    Usage,
    ViewAssessment,
)
from shared.mirror import StateFollower
from shared.settings.evaluator import OpenAIEvaluatorConfig, OracleEvaluatorConfig

log = logging.getLogger("ag.evaluator")
Detail = dict[str, str | int | float | bool | None]


class Provider(Protocol):
    async def start(self) -> None: ...

    async def stop(self) -> None: ...

    async def assess(self, request: AssessRequest) -> AssessReply: ...

    def health_detail(self) -> Detail: ...


# ------------------------------------------------------------------------------------------------ oracle
class OracleProvider:
    """The oracle evaluator: privileged twin state (mirrored like a render worker does), not a VLM."""

    def __init__(
        self,
        bus: Bus,
        spec: OracleEvaluatorConfig,
        views: dict[int, ViewSpec],
        width: int,
        height: int,
        state_wait_s: float,
        scene_timeout_s: float,
        inset: InsetSpec | None = None,
    ) -> None:
        self.spec = spec
        self.oracle = Oracle(spec, views, width, height, inset)
        self.follower = StateFollower(bus, wait_s=state_wait_s, timeout_s=scene_timeout_s)

    async def start(self) -> None:
        self.follower.start()

    async def stop(self) -> None:
        return None

    async def assess(self, request: AssessRequest) -> AssessReply:
        scene, state = await self.follower.get(request.version, request.episode_id)
        task = tasks.load_task(scene.task)
        # The injected latency stands for a VLM's time to answer: the oracle's own computation runs inside it, so
        # that a call takes latency_s (or the computation's time when that is longer), not latency_s plus the
        # oracle's CPU time, which a VLM behind an API would not add.
        started = time.perf_counter()
        try:
            if request.kind == "confirm":
                reply = self.confirm(request, task, scene, state)
            else:
                reply = await asyncio.to_thread(self.oracle.assess, request, task, scene, state)
        finally:
            remaining = self.spec.latency_s - (time.perf_counter() - started)
            if remaining > 0:
                await asyncio.sleep(remaining)
        reply.usage = Usage(calls=1)
        return reply

    def health_detail(self) -> Detail:
        return {}

    def confirm(
        self, request: AssessRequest, task: tasks.TaskSpec, scene: SceneSpec, state: TwinState
    ) -> AssessReply:
        """The completion check: the task's success predicates on the state the check shows (exact: no perception
        model here; the twin's state after re-registration is what the check's views draw)."""
        return AssessReply(
            evaluator=self.spec.name,
            provider=self.spec.provider,
            kind="confirm",
            views=[],
            completion=judge_completion(task, scene, state),
            latency_ms=0.0,
            template_version=ORACLE_TEMPLATE_VERSION,
        )


# --------------------------------------------------------------------------------------------------- VLM
class _Call:
    """The calls of one question (the first ask and its re-asks): what they cost and returned, summed."""

    def __init__(
        self,
        client: ChatClient,
        spec: OpenAIEvaluatorConfig,
        schema: dict[str, Any],
        schema_name: str,
        template_version: str,
        deadline: float,
    ) -> None:
        self.client, self.spec = client, spec
        self.schema, self.schema_name, self.template_version, self.deadline = (
            schema,
            schema_name,
            template_version,
            deadline,
        )
        self.usage = Usage()
        self.raw: list[str] = []
        self.adapted: dict[str, object] = {}
        self.cached = True

    async def ask(self, conversation: list[Message], max_tokens: int) -> ChatResult:
        result = await self.client.complete(
            conversation,
            max_tokens=max_tokens,
            schema=self.schema,
            schema_name=self.schema_name,
            template_version=self.template_version,
            deadline=self.deadline,
        )
        self.cached = self.cached and result.cached
        self.adapted.update(result.adapted)
        usage = self.usage
        if result.cached:
            usage.cached_calls += 1
        else:
            usage.calls += 1
            usage.prompt_tokens += result.prompt_tokens
            usage.completion_tokens += result.completion_tokens
            usage.retries += result.retries
            if self.spec.price is not None:
                usage.cost_usd += self.spec.price.cost(result.prompt_tokens, result.completion_tokens)
        self.raw.append(redact(result.content))
        return result


def _invalid(view: int, reason: str) -> ViewAssessment:
    return ViewAssessment(view=view, valid=False, reason=reason[:500])


class OpenAIProvider:
    """A VLM behind an OpenAI-compatible Chat Completions endpoint."""

    def __init__(self, spec: OpenAIEvaluatorConfig) -> None:
        self.spec = spec
        directory = resolve_path(spec.templates.dir)
        self.templates = {
            kind: prompts.load_template(directory, getattr(spec.templates, kind), kind)
            for kind in PROMPT_KINDS
        }
        self.completion_template = completion_prompt.load_completion_template(
            directory, spec.templates.completion
        )
        self.cache = ResponseCache(resolve_path(spec.cache_dir), spec.cache) if spec.cache != "off" else None
        self.client: ChatClient | None = None
        self.invalid_views = 0
        self.reasks = 0

    def api_key(self) -> str | None:
        if not self.spec.api_key_env:
            return None
        value = os.environ.get(self.spec.api_key_env, "")
        if not value.strip():
            if self.spec.cache == "replay":
                return None  # replay never calls the server
            raise ConfigError(
                f"evaluator {self.spec.name}: the environment variable {self.spec.api_key_env} (api_key_env) is "
                "not set or empty"
            )
        return value.strip()

    async def start(self) -> None:
        self.client = ChatClient(self.spec, self.api_key(), self.cache)

    async def stop(self) -> None:
        if self.client is not None:
            await self.client.close()

    def health_detail(self) -> Detail:
        stats = self.client.stats if self.client else None
        return {
            "model": self.spec.model,
            "cache": self.spec.cache,
            "http_calls": stats.calls if stats else 0,
            "cache_hits": stats.cached if stats else 0,
            "retries": stats.retries if stats else 0,
            "failures": stats.failures if stats else 0,
            "reasks": self.reasks,
            "invalid_views": self.invalid_views,
            "last_error": stats.last_error if stats else "",
            "adapted": ", ".join(a.setting for a in self.client.adaptations.values()) if self.client else "",
            "rate_waited_s": round(self.client.limiter.waited_s, 3) if self.client else 0.0,
        }

    @staticmethod
    def messages(prompt: prompts.RenderedPrompt, images: list[bytes]) -> list[Message]:
        """The first ask of a rendered prompt: the instructions, then the question with its images."""
        return [
            Message.text("system", prompt.system),
            Message("user", (Part(text=prompt.user), *(Part(image=image) for image in images))),
        ]

    async def assess(self, request: AssessRequest) -> AssessReply:
        if request.kind == "confirm":
            return await self.confirm(request)
        client = self.client
        if client is None:
            raise StateError(f"evaluator {self.spec.name}: assess() before start()")
        loop = asyncio.get_running_loop()
        # Answer a little before fusion's own deadline so that it gets our reason rather than a bare timeout.
        deadline = loop.time() + self.spec.timeout_s - min(1.0, 0.1 * self.spec.timeout_s)
        # The schema with its bounds: the client leaves them out where its quirks (configured or adapted) say so.
        prompt = prompts.render(self.templates[request.prompt], request)
        expect = prompt.expectation
        messages = self.messages(prompt, request.images)
        call = _Call(client, self.spec, prompt.schema, prompts.schema_name(expect), prompt.version, deadline)
        usage, raw, adapted, ask = call.usage, call.raw, call.adapted, call.ask

        first = await ask(messages, self.spec.max_tokens)
        notes: list[str] = []
        if first.finish_reason == "length" and self.spec.max_tokens_retry > self.spec.max_tokens:
            usage.reasks += 1
            try:
                first = await ask(messages, self.spec.max_tokens_retry)
            except CacheMiss:
                raise  # a replay that drifted must say so, not quietly answer from less
            except ProviderError as exc:
                notes.append(f"the longer re-ask failed: {exc.message}")
        refusal = self._refusal(first)
        if refusal is not None:
            views = [_invalid(v, f"refused: {refusal}") for v in expect.views]
            return self._reply(
                request, prompt, views, None, usage, raw, call.cached, "the model refused", adapted
            )
        parsed = self._parse(first, expect)
        if not parsed.ok and self.spec.reask:
            usage.reasks += 1
            self.reasks += 1
            follow_up = [
                *messages,
                Message.text("assistant", first.content or "(empty)"),
                Message.text("user", prompt.reask(parsed.errors)),
            ]
            try:
                second = await ask(follow_up, self.spec.max_tokens_retry)
            except CacheMiss:
                raise
            except ProviderError as exc:
                notes.append(f"the re-ask failed: {exc.message}")
            else:
                if self._refusal(second) is None:
                    parsed = self._merge(parsed, self._parse(second, expect))
                else:
                    notes.append("the re-ask was refused")
        views = []
        for view in expect.views:
            if view in parsed.views:
                views.append(parsed.views[view])
            else:
                errors = parsed.view_errors.get(view) or [f"view {view}: no entry"]
                views.append(_invalid(view, "; ".join(errors + parsed.global_errors)))
        reason = "; ".join(parsed.global_errors + notes)
        return self._reply(request, prompt, views, parsed.signals, usage, raw, call.cached, reason, adapted)

    async def confirm(self, request: AssessRequest) -> AssessReply:
        """The completion check (``kind == "confirm"``): one question on the layout, re-asked once when unusable."""
        client = self.client
        if client is None:
            raise StateError(f"evaluator {self.spec.name}: confirm() before start()")
        deadline = (
            asyncio.get_running_loop().time() + self.spec.timeout_s - min(1.0, 0.1 * self.spec.timeout_s)
        )
        prompt = completion_prompt.render_completion(self.completion_template, request)
        messages = [
            Message.text("system", prompt.system),
            Message("user", (Part(text=prompt.user), *(Part(image=image) for image in request.images))),
        ]
        version = prompt.template.version
        call = _Call(client, self.spec, prompt.schema, "antigrounding_completion", version, deadline)
        first = await call.ask(messages, self.spec.max_tokens)
        refusal = self._refusal(first)
        completion, errors = (None, [f"refused: {refusal}"]) if refusal is not None else (None, [])
        if refusal is None:
            completion, errors = completion_prompt.parse_completion(first.content, prompt.stage_count)
            if completion is None and self.spec.reask:
                call.usage.reasks += 1
                self.reasks += 1
                follow_up = [
                    *messages,
                    Message.text("assistant", first.content or "(empty)"),
                    Message.text("user", prompt.reask(errors)),
                ]
                try:
                    second = await call.ask(follow_up, self.spec.max_tokens_retry)
                except CacheMiss:
                    raise
                except ProviderError as exc:
                    errors.append(f"the re-ask failed: {exc.message}")
                else:
                    if self._refusal(second) is None:
                        completion, again = completion_prompt.parse_completion(
                            second.content, prompt.stage_count
                        )
                        errors = again or errors
        return AssessReply(
            evaluator=self.spec.name,
            provider=self.spec.provider,
            kind="confirm",
            views=[],
            completion=completion,
            usage=call.usage,
            latency_ms=0.0,
            template_version=version,
            raw=call.raw,
            cached=call.cached,
            model=self.spec.model,
            reason="" if completion is not None else "; ".join(errors)[:1000],
            adapted=[f"{name}={adapt.toml_value(value)}" for name, value in sorted(call.adapted.items())],
        )

    @staticmethod
    def _refusal(result: ChatResult) -> str | None:
        if result.refusal:
            return result.refusal.strip()[:300]
        if result.finish_reason == "content_filter":
            return "the server's content filter stopped the answer"
        return parsing.detect_refusal(result.content)

    @staticmethod
    def _parse(result: ChatResult, expect: prompts.Expectation) -> parsing.Parsed:
        parsed = parsing.parse_answer(result.content, expect)
        if result.finish_reason == "length" and not parsed.ok:
            parsed.global_errors.insert(0, "the answer was cut off at the token limit: answer more briefly")
        return parsed

    @staticmethod
    def _merge(first: parsing.Parsed, second: parsing.Parsed) -> parsing.Parsed:
        """Per view the re-ask's usable entry, else the first answer's; the same for the signals."""
        merged = parsing.Parsed(repaired=first.repaired or second.repaired)
        for view in set(first.views) | set(first.view_errors) | set(second.views) | set(second.view_errors):
            if view in second.views:
                merged.views[view] = second.views[view]
            elif view in first.views:
                merged.views[view] = first.views[view]
            else:
                merged.view_errors[view] = second.view_errors.get(view) or first.view_errors.get(view, [])
        merged.signals = second.signals or first.signals
        if merged.signals is None:
            merged.global_errors = second.global_errors or first.global_errors
        return merged

    def _reply(
        self,
        request: AssessRequest,
        prompt: prompts.RenderedPrompt,
        views: list[ViewAssessment],
        signals: Signals | None,
        usage: Usage,
        raw: list[str],
        cached: bool,
        reason: str,
        adapted: dict[str, object],
    ) -> AssessReply:
        invalid = [v for v in views if not v.valid]
        self.invalid_views += len(invalid)
        for view in invalid:
            log.warning("evaluator %s: view %d unusable: %s", self.spec.name, view.view, view.reason)
        return AssessReply(
            evaluator=self.spec.name,
            provider=self.spec.provider,
            kind=request.kind,
            views=views,
            signals=signals,
            usage=usage,
            latency_ms=0.0,
            template_version=prompt.version,
            raw=raw,
            cached=cached,
            model=self.spec.model,
            reason=reason[:1000],
            adapted=[f"{name}={adapt.toml_value(value)}" for name, value in sorted(adapted.items())],
        )
