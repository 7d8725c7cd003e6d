"""``ag vlm probe``: ask a configured VLM endpoint a few small questions before an episode spends anything on it.

    ag vlm probe --evaluator NAME [--config FILE] [--set KEY=VALUE] [--json]

The questions go through the evaluator's own client (its quirks, the adaptations a worker would make, no cache):

1. the colour of a one-colour image: is the server reachable, does it take the image, does the model
   see it (a model that gets no pixels cannot name the colour);
2. the episode's own questions about a rendered view of sponge_stacking (its three start views one by one, then the
   three side by side, as a step asks them): which structured-output mode works, whether the answers validate,
   temperature, latency, tokens per answer, cost per call and per step under the evaluator's price table;
3. the first view question again with a 16-token limit: whether the token field bounds generation (a server that
   ignores it generates without bound and the re-ask of a cut-off answer never fires); else the other field.

It prints what it found and the ``quirks`` table to paste into the evaluator's ``[[evaluators]]`` entry (what the
adaptations switched, and a token field that works). Exit 0 when the evaluator can run an episode, 1 when it cannot
(the reason in one line), 2 for bad input (an unknown or non-VLM evaluator, a missing key variable, a bad config).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import secrets
import statistics
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.cli.bench.estimate import calls_per_step
from services.cli.common import EXIT_FAILED, EXIT_OK, add_config_args, load_config, run, tool_parser
from services.evaluator import adapt, prompts
from services.evaluator.chat import ChatClient, ChatResult, Message, Part, Refused
from services.evaluator.providers import OpenAIProvider
from services.render.renderer import SceneMirror
from services.twin.twin import DigitalTwin
from shared import tasks
from shared.cameras import load_views
from shared.config import resolve_path
from shared.errors import AGError, ConfigError, ProviderError
from shared.imaging import compose_layout, decode_png, encode_png
from shared.messages import AssessReply, AssessRequest, FilterRequest, Proposal, Segment
from shared.settings.evaluator import OpenAIEvaluatorConfig
from shared.settings.project import ProjectConfig

TASK, SEED = "sponge_stacking", 0
COLOUR, COLOUR_RGB = "green", (40, 200, 60)
# Asked as JSON: JSON mode (quirks.response_format = "json_object") refuses a question that does not name JSON.
COLOUR_PROMPT = (
    'What colour fills this image? Answer with one JSON object: {"colour": "red"}, {"colour": "green"} or '
    '{"colour": "blue"}.'
)
SHORT_LIMIT = 16  # tokens: far below any structured answer (one view, four candidates: ~120 tokens)
# Candidate moves from the start pose: short, down and sideways, as a first step samples them.
MOVES = ((0.06, 0.0, -0.04), (-0.06, 0.0, -0.04), (0.0, 0.06, -0.04), (0.0, -0.06, -0.04))


@dataclass
class Scene:
    """The rendered question material: the task's start, a few candidates, the start views and their layout."""

    context: Any
    segments: list[Segment]
    views: dict[int, bytes]
    layout: bytes
    insets: int = 0  # the most detail insets a view was drawn with ([render.inset]): the prompt says so


def render_scene(config: ProjectConfig) -> Scene:
    """sponge_stacking's start with four filtered candidates, drawn by the render worker's own mirror."""
    twin = DigitalTwin(config.twin, "probe", secrets.token_bytes(32))
    mirror = SceneMirror(config.render.renderer)
    try:
        reset = twin.reset("probe", TASK, SEED)
        here = np.array(reset.state.tcp.position)
        proposals = [Proposal(id=k + 1, target=tuple(here + np.array(d))) for k, d in enumerate(MOVES)]
        filtered = twin.filter(
            FilterRequest(episode_id="probe", version=reset.state.version, stage=0, proposals=proposals)
        )
        segments = [o.segment for o in filtered.outcomes if o.segment is not None]
        if not segments or twin.scene is None:
            raise AGError(f"{TASK}: no candidate of the probe passed the twin's filter")
        mirror.load(twin.scene)
        mirror.apply(reset.state)
        specs = load_views(resolve_path(config.render.views_file))
        active = [v for v in config.fusion.initial_views if v in specs][: config.fusion.active_views]
        width, height, marks = config.render.width, config.render.height, config.render.marks
        inset = config.render.inset.requested()
        views = {v: mirror.render(specs[v], width, height, segments, marks, [], inset=inset) for v in active}
    finally:
        mirror.close()
        twin.close()
    ids = [s.id for s in segments]
    layout = encode_png(compose_layout([decode_png(views[v]) for v in active], active, ids))
    return Scene(tasks.load_task(TASK).context(0), segments, views, layout, config.render.inset.per_view())


@dataclass
class Probe:
    """What the probe found; ``result()`` is the printed report."""

    spec: OpenAIEvaluatorConfig
    calls_per_step: tuple[int, int]  # ranking, assessment
    found: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    latencies: list[float] = field(default_factory=list)
    replies: dict[str, list[AssessReply]] = field(default_factory=lambda: {"view": [], "assess": []})
    token_field: str | None = None
    reason: str = ""

    def fail(self, reason: str) -> None:
        self.reason = self.reason or reason

    def quirks(self, client: ChatClient | None) -> dict[str, Any]:
        chosen = dict(client.adapted()) if client is not None else {}
        if self.token_field is not None and self.token_field != self.spec.quirks.max_tokens_field:
            chosen["max_tokens_field"] = self.token_field
        return chosen

    def result(self, client: ChatClient | None) -> dict[str, Any]:
        def mean(values: list[int]) -> float | None:
            return round(statistics.fmean(values), 1) if values else None

        tokens = {
            kind: {
                "prompt": mean([r.usage.prompt_tokens for r in replies if r.usage.calls]),
                "completion": mean([r.usage.completion_tokens for r in replies if r.usage.calls]),
            }
            for kind, replies in self.replies.items()
        }
        per_call = per_step = None
        price, view, whole = self.spec.price, tokens["view"], tokens["assess"]
        ranked, assessed = self.calls_per_step
        mixed = None  # tokens of the mean call of a step: what ag bench tasks --estimate multiplies
        if view["prompt"] is not None and whole["prompt"] is not None:
            mixed = {
                k: round((ranked * (view[k] or 0) + assessed * (whole[k] or 0)) / (ranked + assessed))
                for k in ("prompt", "completion")
            }
        if price is None:
            self.warnings.append("no price table ([[evaluators]] price): cost unknown")
        elif view["prompt"] is not None and whole["prompt"] is not None:
            per_call = price.cost(round(view["prompt"]), round(view["completion"] or 0))
            per_assess = price.cost(round(whole["prompt"]), round(whole["completion"] or 0))
            per_step = round(ranked * per_call + assessed * per_assess, 6)
            per_call = round(per_call, 6)
        quirks = self.quirks(client)
        adaptations = [
            {"quirk": a.quirk, "from": a.old, "to": a.new, "why": a.why}
            for a in (client.adaptations.values() if client is not None else [])
        ]
        return {
            "evaluator": self.spec.name,
            "model": self.spec.model,
            "url": self.spec.chat_url,
            **self.found,
            "median_latency_ms": round(statistics.median(self.latencies), 1) if self.latencies else None,
            "tokens_per_answer": tokens,
            "calls_per_step": sum(self.calls_per_step),
            "cost_per_call_usd": per_call,
            "cost_per_step_usd": per_step,
            "adaptations": adaptations,
            "quirks": quirks,
            "quirks_toml": "quirks = { "
            + ", ".join(f"{k} = {adapt.toml_value(v)}" for k, v in sorted(quirks.items()))
            + " }"
            if quirks
            else "",
            "tokens_per_call": mixed,
            "tokens_per_call_toml": ""
            if mixed is None
            else f"tokens_per_call = {{ prompt = {mixed['prompt']}, completion = {mixed['completion']} }}",
            "warnings": self.warnings,
            "ok": not self.reason,
            "reason": self.reason,
        }


class Prober:
    def __init__(self, config: ProjectConfig, spec: OpenAIEvaluatorConfig) -> None:
        self.config = config
        # The server, not the cache, is what is probed: nothing is read from or written to it.
        self.spec = spec.model_copy(update={"cache": "off"})
        self.provider = OpenAIProvider(self.spec)
        self.probe = Probe(spec, calls_per_step(config))

    def deadline(self) -> float:
        return asyncio.get_running_loop().time() + self.spec.timeout_s

    async def run(self) -> dict[str, Any]:
        await self.provider.start()
        try:
            await self._questions()
        finally:
            await self.provider.stop()
        return self.probe.result(self.provider.client)

    async def _questions(self) -> None:
        probe, found = self.probe, self.probe.found
        client = self.provider.client
        assert client is not None
        found.update(reachable=None, image_accepted=None, image_seen=None)
        try:
            answer = await self._colour(client)
        except ProviderError as exc:
            found["reachable"] = "connection failed" not in exc.message and exc.code != "timeout"
            # Refused for the image itself (no vision, no encoding that works), or for something else (a key).
            no_images = adapt.no_images(adapt.Refusal(0, exc.message)) or isinstance(exc, Refused)
            found["image_accepted"] = False if found["reachable"] and no_images else None
            probe.fail(exc.message)
            return
        found.update(reachable=True, image_accepted=True, image_seen=COLOUR in answer.content.lower())
        if not found["image_seen"]:
            probe.fail(
                f"the model did not see the image: asked the colour of a {COLOUR} image, it answered "
                f"{answer.content.strip()[:80]!r}"
            )
            return
        scene = await asyncio.to_thread(render_scene, self.config)
        try:
            await self._structured(scene)
        except ProviderError as exc:
            probe.fail(exc.message)
            return
        found["structured_output"] = client.quirks.response_format
        found["temperature_accepted"] = (
            client.quirks.send_temperature if self.spec.quirks.send_temperature else None
        )
        replies = probe.replies["view"] + probe.replies["assess"]
        found["reasks"] = sum(r.usage.reasks for r in replies)
        unusable = [v.reason for r in replies for v in r.views if not v.valid]
        unusable += [r.reason or "no signals" for r in replies if r.signals is None]
        found["answers_valid"] = not unusable
        if unusable:
            probe.fail(f"unusable answers ({len(unusable)}), the first: {unusable[0]}")
            return
        await self._token_field(scene)

    async def _colour(self, client: ChatClient) -> ChatResult:
        image = encode_png(np.full((64, 64, 3), COLOUR_RGB, dtype=np.uint8))
        return await client.complete(
            [Message("user", (Part(text=COLOUR_PROMPT), Part(image=image)))],
            max_tokens=self.spec.max_tokens,
            schema=None,
            schema_name="colour",
            template_version="probe",
            deadline=self.deadline(),
        )

    def _request(self, scene: Scene, kind: str, views: list[int], image: bytes) -> AssessRequest:
        return AssessRequest(
            episode_id="probe",
            step=0,
            version=0,
            kind=kind,  # type: ignore[arg-type]
            prompt="structured",
            task=scene.context,
            segments=scene.segments,
            views=views,
            images=[image],
            insets=scene.insets,
        )

    async def _structured(self, scene: Scene) -> None:
        questions = [("view", [v], png) for v, png in scene.views.items()]
        questions.append(("assess", list(scene.views), scene.layout))
        for kind, views, image in questions:  # one at a time: each latency is the server's alone
            started = time.perf_counter()
            reply = await self.provider.assess(self._request(scene, kind, views, image))
            self.probe.latencies.append((time.perf_counter() - started) * 1000)
            self.probe.replies[kind].append(reply)

    async def _token_field(self, scene: Scene) -> None:
        client = self.provider.client
        assert client is not None
        view, png = next(iter(scene.views.items()))
        request = self._request(scene, "view", [view], png)
        field_now = client.quirks.max_tokens_field
        if await self._bounded(client, request):
            self.probe.token_field = field_now
        else:
            other = "max_completion_tokens" if field_now == "max_tokens" else "max_tokens"
            spec = self.spec.model_copy(
                update={"quirks": client.quirks.model_copy(update={"max_tokens_field": other})}
            )
            trial = ChatClient(spec, self.provider.api_key())
            try:
                works = await self._bounded(trial, request)
            finally:
                await trial.close()
            self.probe.token_field = other if works else None
            self.probe.warnings.append(
                f"the server ignores {field_now}: generation is unbounded and an answer cut off is never asked "
                + (f"again; {other} bounds it" if works else "again; neither token field bounds it")
            )
        self.probe.found["token_field"] = self.probe.token_field
        self.probe.found["token_limit_honoured"] = self.probe.token_field is not None

    async def _bounded(self, client: ChatClient, request: AssessRequest) -> bool:
        prompt = prompts.render(self.provider.templates["structured"], request)
        result = await client.complete(
            self.provider.messages(prompt, request.images),
            max_tokens=SHORT_LIMIT,
            schema=prompt.schema,
            schema_name=prompts.schema_name(prompt.expectation),
            template_version=prompt.version,
            deadline=self.deadline(),
        )
        return result.finish_reason == "length" or 0 < result.completion_tokens <= SHORT_LIMIT


def _evaluator(config: ProjectConfig, name: str) -> OpenAIEvaluatorConfig:
    spec = config.evaluator(name)
    if not isinstance(spec, OpenAIEvaluatorConfig):
        raise ConfigError(
            f"--evaluator {name}: provider {spec.provider!r} is not a VLM; ag vlm probe asks provider = 'openai' "
            "evaluators"
        )
    return spec


def _print(result: dict[str, Any]) -> None:
    status = "can run an episode" if result["ok"] else f"cannot run an episode: {result['reason']}"
    print(f"evaluator {result['evaluator']} ({result['model']} at {result['url']}): {status}")
    for key in (
        "reachable",
        "image_accepted",
        "image_seen",
        "structured_output",
        "answers_valid",
        "reasks",
        "token_field",
        "temperature_accepted",
        "median_latency_ms",
        "tokens_per_answer",
        "calls_per_step",
        "cost_per_call_usd",
        "cost_per_step_usd",
    ):
        if key in result:
            print(f"  {key}: {result[key]}")
    for adaptation in result["adaptations"]:
        before, after = (adapt.toml_value(adaptation[k]) for k in ("from", "to"))
        print(f"  adapted: {adaptation['quirk']} {before} -> {after} ({adaptation['why']})")
    for warning in result["warnings"]:
        print(f"  warning: {warning}")
    paste = [line for line in (result["quirks_toml"], result["tokens_per_call_toml"]) if line]
    if paste:
        print(f"paste into the [[evaluators]] table of {result['evaluator']}:")
        print("\n".join(f"  {line}" for line in paste))


def main(argv: list[str], prog: str = "ag vlm") -> int:
    parser = tool_parser(prog, __doc__)
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    head, _, rest = (__doc__ or "").strip().partition("\n\n")
    probe = commands.add_parser(
        "probe",
        help="ask a configured VLM endpoint a few small questions",
        description=head,
        epilog=rest,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    probe.add_argument(
        "--evaluator", required=True, metavar="NAME", help="a configured provider = 'openai' evaluator"
    )
    probe.add_argument("--json", action="store_true", help="print the result as one JSON object")
    add_config_args(probe)
    args = parser.parse_args(argv)

    def body() -> int:
        config, _ = load_config(args)
        spec = _evaluator(config, args.evaluator)
        result = asyncio.run(Prober(config, spec).run())
        if args.json:
            print(json.dumps(result, ensure_ascii=False))
        else:
            _print(result)
        return EXIT_OK if result["ok"] else EXIT_FAILED

    return run(f"{prog} {args.command}", body)
