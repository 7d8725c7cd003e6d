"""``ag replay EPISODE --evaluator NAME``: re-score an episode's logged steps with an evaluator, and say where the
decision would have differed.

For every step that made a decision, the step's recorded assessment question is asked again — the same candidates
(``StepRecord.segments``), the same active views, the stored layout image, the same task context and seed — to the
named evaluator, run in this process: the oracle from the recorded scene and pre-step state, a VLM through its
provider and response cache (``cache = "replay"`` answers from the cache only). The answers are fused with the
paper's Eq. 3 and 5 and the new choice is compared with the recorded one. Replaying with the evaluator that ran
reproduces the recorded decisions exactly.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from typing import Any

import numpy as np

from services.config import ProjectConfig, load_project_config
from services.control.records import EpisodeRecord, StepRecord
from services.control.store import EpisodeStore
from services.evaluator.config import OracleEvaluatorConfig
from services.evaluator.oracle import Oracle
from services.evaluator.providers import OpenAIProvider
from services.fusion import equations as eq
from shared import tasks
from shared.cameras import load_views
from shared.config import resolve_path
from shared.errors import AGError
from shared.messages import AssessReply, AssessRequest, SceneSpec, Segment, TwinState


class Replayer:
    def __init__(self, config: ProjectConfig, evaluator: str, store: EpisodeStore) -> None:
        self.config = config
        self.spec = config.evaluator(evaluator)
        self.store = store
        self.weights = eq.check_weights(config.fusion.weights)
        self.views = load_views(resolve_path(config.render.views_file))
        self._provider: Any = None

    async def ask(
        self, request: AssessRequest, scene: SceneSpec, state: TwinState, task: tasks.TaskSpec
    ) -> AssessReply:
        if isinstance(self.spec, OracleEvaluatorConfig):
            oracle = Oracle(self.spec, self.views, self.config.render.width, self.config.render.height)
            return oracle.assess(request, task, scene, state)
        if self._provider is None:
            self._provider = OpenAIProvider(self.spec)  # type: ignore[arg-type]
            await self._provider.start()
        return await self._provider.assess(request)

    async def close(self) -> None:
        if self._provider is not None:
            await self._provider.stop()

    def question(self, record: EpisodeRecord, step: StepRecord, task: tasks.TaskSpec) -> AssessRequest:
        prompt = {"svt": "holistic", "pivot": "pivot"}.get(record.variant, "structured")
        layout = self.store.image_path(step.images["layout"]) if "layout" in step.images else None
        return AssessRequest(
            episode_id=record.id,
            step=step.index,
            version=step.version,
            kind="assess",
            prompt=prompt,  # type: ignore[arg-type]
            task=task.context(step.stage).model_copy(update={"instruction": record.instruction}),
            segments=[Segment.model_validate(s) for s in step.segments],
            views=step.active_views,
            images=[layout.read_bytes()] if layout is not None else [],
            seed=record.seed,
        )

    def choose(
        self, reply: AssessReply, ids: list[int], active: list[int]
    ) -> tuple[int | None, dict[int, float]]:
        per_view, clarity = {}, {}
        for answer in reply.views:
            if answer.view in active and answer.valid and {s.id for s in answer.scores} == set(ids):
                by_id = {s.id: s.as_vector() for s in answer.scores}
                per_view[answer.view] = np.stack([by_id[i] for i in ids])[None, :, :]
                clarity[answer.view] = answer.clarity
        if not per_view:
            return None, {}
        alpha = eq.fusion_weights(clarity, {v: 0.0 for v in per_view}, self.config.fusion.lambda_c)
        scores = eq.final_scores(per_view, alpha, self.weights)
        return ids[int(np.argmax(scores))], {i: float(s) for i, s in zip(ids, scores, strict=True)}

    async def replay(self, record: EpisodeRecord) -> dict[str, Any]:
        if record.scene is None:
            raise AGError(f"episode {record.id} was recorded without its scene: it cannot be replayed")
        if record.variant == "pivot":
            raise AGError(
                "the PIVOT-style baseline's picks are not replayed (its rounds resample candidates)"
            )
        scene = SceneSpec.model_validate(record.scene)
        task = tasks.load_task(record.task)
        rows = []
        for step in record.steps:
            if step.chosen is None or not step.segments or step.state is None or not step.active_views:
                continue
            request = self.question(record, step, task)
            reply = await self.ask(request, scene, TwinState.model_validate(step.state), task)
            ids = [s.id for s in request.segments]
            chosen, scores = self.choose(reply, ids, step.active_views)
            rows.append(
                {
                    "step": step.index,
                    "recorded": step.chosen,
                    "replayed": chosen,
                    "differs": chosen != step.chosen,
                    "recorded_score": step.chosen_score,
                    "replayed_scores": {str(k): round(v, 3) for k, v in scores.items()},
                    "cached": reply.cached,
                }
            )
        differing = [r for r in rows if r["differs"]]
        return {
            "episode": record.id,
            "evaluator": self.spec.name,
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
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    parser.add_argument("episode", help="episode id")
    parser.add_argument("--evaluator", required=True, help="a configured evaluator name")
    parser.add_argument("--config", help="config (default: $AG_CONFIG or configs/default.toml)")
    parser.add_argument("--store", help="episode store (default: [control] store)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    try:
        config, _ = load_project_config(args.config, args.set)
        store = EpisodeStore(resolve_path(args.store or config.control.store))
        try:
            record = store.get(args.episode)
            if record is None:
                raise AGError(f"no episode {args.episode!r} in {store.path}")
            result = asyncio.run(_replay(Replayer(config, args.evaluator, store), record))
        finally:
            store.close()
    except AGError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
    else:
        print(f"episode {result['episode']} ({'+'.join(result['recorded_evaluators'])}) replayed with {result['evaluator']}: "
              f"{result['differing']} of {result['decisions']} decisions differ")  # fmt: skip
        for row in result["steps"]:
            if row["differs"]:
                print(
                    f"  step {row['step']}: recorded T{row['recorded']}, replay T{row['replayed']}  {row['replayed_scores']}"
                )
    return 0
