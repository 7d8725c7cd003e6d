"""``ag replay EPISODE``: ask an episode's recorded assessment questions again, and say where a decision differs.

    ag replay EPISODE [--evaluator NAME ...] [--store PATH] [--config FILE] [--set KEY=VALUE] [--json]

For every step that made a decision, the step's recorded assessment question is asked again — the same candidates
(``StepRecord.segments``), the same active views, the stored layout image, the same task context and seed — to each
evaluator (default: the evaluators that ran the episode), run in this process: the oracle from the recorded scene
and pre-step state, a VLM through its provider and response cache (``cache = "replay"`` answers from the cache
only). The answers are fused by the fusion service's own function (``services.fusion.fuse``: Eq. 7 σ_v, Eq. 2 α_v,
Eq. 3 S_j), evaluators that failed a call of the recorded step left out as they were, and the new choice is compared
with the recorded one. Replaying with the evaluators that ran reproduces every recorded decision.
PIVOT-style episodes are not replayed: their rounds resample candidates.
"""

from __future__ import annotations

import asyncio
import json
from typing import Any

from services.cli.common import (
    EXIT_OK,
    add_config_args,
    add_store_arg,
    load_config,
    read_store,
    run,
    tool_parser,
)
from services.control.records import EpisodeRecord, StepRecord
from services.control.store import EpisodeStore
from services.evaluator.oracle import Oracle
from services.evaluator.providers import OpenAIProvider
from services.fusion.fuse import NO_VALID_VIEW, fuse
from shared import tasks
from shared.cameras import load_views
from shared.config import resolve_path
from shared.errors import AGError
from shared.messages import (
    AssessReply,
    AssessRequest,
    SceneSpec,
    Segment,
    TwinState,
    check_weights,
    policy_name,
    prompt_for,
)
from shared.settings.evaluator import OracleEvaluatorConfig
from shared.settings.project import ProjectConfig


class Replayer:
    """Asks recorded questions again with the configured evaluators ``names`` and fuses their answers."""

    def __init__(self, config: ProjectConfig, names: list[str], store: EpisodeStore) -> None:
        self.config = config
        self.specs = [config.evaluator(name) for name in names]
        self.store = store
        self.weights = check_weights(config.fusion.weights)
        self.views = load_views(resolve_path(config.render.views_file))
        self._oracles: dict[str, Oracle] = {}
        self._providers: dict[str, OpenAIProvider] = {}

    @property
    def names(self) -> list[str]:
        return [spec.name for spec in self.specs]

    async def ask(
        self, name: str, request: AssessRequest, scene: SceneSpec, state: TwinState, task: tasks.TaskSpec
    ) -> AssessReply:
        spec = self.config.evaluator(name)
        if isinstance(spec, OracleEvaluatorConfig):
            if name not in self._oracles:
                render = self.config.render
                self._oracles[name] = Oracle(
                    spec, self.views, render.width, render.height, render.inset.requested()
                )
            return self._oracles[name].assess(request, task, scene, state)
        if name not in self._providers:
            provider = OpenAIProvider(spec)
            await provider.start()
            self._providers[name] = provider
        return await self._providers[name].assess(request)

    async def close(self) -> None:
        for provider in self._providers.values():
            await provider.stop()

    def question(
        self, record: EpisodeRecord, step: StepRecord, task: tasks.TaskSpec, scene: SceneSpec
    ) -> AssessRequest:
        layout = self.store.image_path(step.images["layout"]) if "layout" in step.images else None
        return AssessRequest(
            episode_id=record.id,
            # The number the question was asked under (a planned-ahead episode's serial index).
            step=step.index if step.serial_index is None else step.serial_index,
            version=step.version,
            kind="assess",
            prompt=prompt_for(record.variant),
            # With the scene, as control asks: the Set-of-Mark legend is part of the prompt a VLM's cache keys.
            task=task.context(step.stage, scene).model_copy(update={"instruction": record.instruction}),
            segments=[Segment.model_validate(s) for s in step.segments],
            views=step.active_views,
            images=[layout.read_bytes()] if layout is not None else [],
            seed=record.seed,
            # The layout was drawn with the replaying config's inset setting, which the episode is replayed under.
            insets=self.config.render.inset.per_view() if layout is not None else 0,
        )

    async def replay_step(
        self, record: EpisodeRecord, step: StepRecord, scene: SceneSpec, task: tasks.TaskSpec
    ) -> dict[str, Any]:
        request = self.question(record, step, task, scene)
        state = TwinState.model_validate(step.state)
        replies = await asyncio.gather(
            *(self.ask(name, request, scene, state, task) for name in self.names), return_exceptions=True
        )
        answers: dict[str, AssessReply] = {}
        # Evaluators that failed a call of the recorded step (a ranking question) were left out of its fusion.
        failed = {
            o["evaluator"]: o.get("reason", "")
            for o in step.evaluators
            if not o.get("ok", True) and o.get("reason") != NO_VALID_VIEW and o["evaluator"] in self.names
        }
        for name, reply in zip(self.names, replies, strict=True):
            if isinstance(reply, AGError):
                failed[name] = f"{reply.code}: {reply.message}"
            elif isinstance(reply, BaseException):
                raise reply
            else:
                answers[name] = reply
        ids = [s.id for s in request.segments]
        fused = fuse(
            ids,
            step.active_views,
            answers,
            asked=self.names,
            weights=self.weights,
            lambda_c=self.config.fusion.lambda_c,
            prompt=request.prompt,
            quorum=min(self.config.fusion.quorum, len(self.names)),
            failed=failed,
        )
        return {
            "step": step.index,
            "recorded": step.chosen,
            "replayed": fused.chosen,
            "differs": fused.chosen != step.chosen,
            "recorded_score": step.chosen_score,
            "replayed_scores": {str(k): round(v, 3) for k, v in fused.scores.items()},
            "sigma": {str(v): round(s, 4) for v, s in fused.sigma.items()},
            "cached": all(reply.cached for reply in answers.values()),
            "reason": fused.reason,
        }

    async def replay(self, record: EpisodeRecord) -> dict[str, Any]:
        if record.scene is None:
            raise AGError(f"episode {record.id} was recorded without its scene: it cannot be replayed")
        if record.variant == "pivot":
            raise AGError(
                "the PIVOT-style baseline's picks are not replayed (its rounds resample candidates)"
            )
        if policy_name(record.variant):
            raise AGError(
                f"episode {record.id} ran the VLA {record.variant}: it asked no evaluator, nothing to replay"
            )
        scene = SceneSpec.model_validate(record.scene)
        task = tasks.load_task(record.task)
        rows = []
        for step in record.steps:
            if step.chosen is None or not step.segments or step.state is None or not step.active_views:
                continue
            rows.append(await self.replay_step(record, step, scene, task))
        differing = [r for r in rows if r["differs"]]
        return {
            "episode": record.id,
            "evaluators": self.names,
            "recorded_evaluators": record.evaluators,
            "decisions": len(rows),
            "differing": len(differing),
            "steps": rows,
        }


async def _replay(replayer: Replayer, record: EpisodeRecord) -> dict[str, Any]:
    try:
        return await replayer.replay(record)
    finally:
        await replayer.close()


def main(argv: list[str], prog: str = "ag replay") -> int:
    parser = tool_parser(prog, __doc__)
    parser.add_argument("episode", help="episode id")
    parser.add_argument(
        "--evaluator",
        action="append",
        default=[],
        metavar="NAME",
        help="a configured evaluator to replay with (repeatable; default: the evaluators that ran the episode)",
    )
    add_store_arg(parser)
    parser.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    add_config_args(parser)
    args = parser.parse_args(argv)

    def body() -> int:
        config, _ = load_config(args)
        with read_store(args, config) as store:
            record = store.require(args.episode)
            replayer = Replayer(config, args.evaluator or record.evaluators, store)
            result = asyncio.run(_replay(replayer, record))
        if args.json:
            print(json.dumps(result))
            return EXIT_OK
        print(
            f"episode {result['episode']} ({'+'.join(result['recorded_evaluators'])}) replayed with "
            f"{'+'.join(result['evaluators'])}: {result['differing']} of {result['decisions']} decisions differ"
        )
        for row in result["steps"]:
            if row["differs"]:
                print(
                    f"  step {row['step']}: recorded T{row['recorded']}, replay T{row['replayed']}  {row['replayed_scores']}"
                )
        return EXIT_OK

    return run(prog, body)
