"""The completion check ([control] confirm_completion, issue 30 §1): a completion signal is confirmed by looking
again. The oracle's answer from the task's predicates and which stage it names; the VLM's prompt, schema and parsing;
fusion's check over real Zenoh services; and a whole episode whose evaluators signal completion too soon, refused
and gone on with, against the paper's loop that ends on the signal."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from services.evaluator.completion import judge_completion
from services.evaluator.completion_prompt import (
    answer_schema,
    load_completion_template,
    parse_completion,
    render_completion,
)
from services.evaluator.service import EvaluatorService
from services.fusion.service import FusionService
from services.render.service import RenderService
from services.twin.service import TwinService
from shared import keys, tasks
from shared.config import PROJECT_ROOT
from shared.messages import AssessRequest, ConfirmRequest, ResetRequest
from shared.settings.project import ProjectConfig

from .conftest import twin_after
from .test_vlm_servers import started, table, whole_system_episode
from .vlm_servers import FakeModel, Generated, OpenAIChat, Seen, default_answer, tokens

TIMEOUT = 20.0
SPONGE = tasks.load_task("sponge_stacking")  # stages: 0 grasp the yellow sponge, 1 place it on the red one


# ------------------------------------------------------------------------------------------- the oracle
def test_the_oracle_names_the_stage_whose_work_is_undone_and_confirms_a_finished_task():
    scene = SPONGE.reset(0)
    for done, attached_after, expected in ((0, None, 0), (1, "yellow_sponge", 1)):
        twin = twin_after("sponge_stacking", 0, done)
        try:
            state = twin.snapshot()
        finally:
            twin.close()
        assert state.attached == attached_after
        answer = judge_completion(SPONGE, scene, state)
        # Nothing done: grasp the sponge first. Grasped, not placed: placing it is what is left.
        assert not answer.complete and answer.unfinished_stage == expected, answer
        assert answer.reason  # the predicate's own words
    twin = twin_after("sponge_stacking", 0, len(SPONGE.stages))
    try:
        finished = twin.snapshot()
    finally:
        twin.close()
    assert judge_completion(SPONGE, scene, finished).complete
    # The same stack knocked apart after the release: the sponge is not held, so the grasp comes first again.
    knocked = finished.model_copy(deep=True)
    body = next(b for b in knocked.bodies if b.name == "yellow_sponge")
    body.position = (body.position[0] + 0.08, body.position[1], body.position[2])
    answer = judge_completion(SPONGE, scene, knocked)
    assert not answer.complete and answer.unfinished_stage == 0


# ------------------------------------------------------------------------------------------ the VLM side
def _confirm_question(views: list[int] | None = None) -> AssessRequest:
    context = SPONGE.context(1, with_stages=True)
    return AssessRequest(
        episode_id="ep", step=3, version=7, kind="confirm", task=context, views=views or [1, 4, 7]
    )


def test_the_completion_prompt_names_every_stage_and_its_schema_requires_every_field():
    template = load_completion_template(PROJECT_ROOT / "configs" / "prompts", "completion-v1")
    prompt = render_completion(template, _confirm_question())
    assert "1. grasp" in prompt.user.lower() and "2. place" in prompt.user.lower()
    assert "View 1, View 4, View 7" in prompt.user and "$" not in prompt.user + prompt.system
    schema = answer_schema(2)
    assert schema["required"] == ["task_complete", "unfinished_stage", "reason"]
    assert schema["properties"]["unfinished_stage"] == {"type": "integer", "minimum": 0, "maximum": 2}
    assert prompt.template.version == "completion-v1" and "does not" in prompt.reask(["does not parse"])


@pytest.mark.parametrize(
    ("text", "complete", "stage", "error"),
    [
        ('{"task_complete": true, "unfinished_stage": 0, "reason": "stacked"}', True, None, None),
        ('{"task_complete": false, "unfinished_stage": 2, "reason": "off the red"}', False, 1, None),
        (
            'Sure.\n```json\n{"task_complete": "false", "unfinished_stage": 1.0, "reason": ""}\n```',
            False,
            0,
            None,
        ),
        ('{"task_complete": false, "unfinished_stage": 0, "reason": "?"}', None, None, "name its first"),
        ('{"task_complete": false, "unfinished_stage": 3, "reason": "?"}', None, None, "from 0 to 2"),
        ('{"task_complete": "maybe", "unfinished_stage": 1}', None, None, "task_complete"),
        ("I cannot tell.", None, None, "no JSON"),
    ],
)
def test_a_completion_answer_is_parsed_or_refused_with_what_was_wrong(text, complete, stage, error):
    answer, errors = parse_completion(text, 2)
    if error is None:
        assert answer is not None and not errors
        assert answer.complete is complete and answer.unfinished_stage == stage
    else:
        assert answer is None and any(error in e for e in errors), errors


def test_a_confirm_question_draws_no_candidates_and_names_the_stages():
    candidate = {"id": 1, "waypoints": [[0, 0, 0]] * 2, "orientations": [[1, 0, 0, 0]] * 2}
    with pytest.raises(ValueError, match="draws no candidates"):
        AssessRequest.model_validate({**_confirm_question().model_dump(), "segments": [candidate]})
    with pytest.raises(ValueError, match=r"task\.stages"):
        AssessRequest(episode_id="e", step=0, version=1, kind="confirm", task=SPONGE.context(1), views=[1])
    with pytest.raises(ValueError, match="at least one candidate"):
        AssessRequest(episode_id="e", step=0, version=1, kind="assess", task=SPONGE.context(1), views=[1])


# --------------------------------------------------------------------------------- fusion, real services
async def test_fusion_checks_completion_on_fresh_views_with_every_evaluator(start_service, client_bus):
    for service, instance in (
        (TwinService, "main"),
        (RenderService, "w0"),
        (EvaluatorService, "oracle"),
        (FusionService, "main"),
    ):
        await start_service(service, instance)
    reset = await client_bus.request(
        keys.TWIN_RESET.key("c0", "main"),
        keys.TWIN_RESET,
        ResetRequest(episode_id="ep1", task="sponge_stacking", seed=0),
        TIMEOUT,
    )
    request = ConfirmRequest(
        episode_id="ep1",
        step=5,
        version=reset.state.version,
        task=SPONGE.context(1, with_stages=True),
        evaluators=["oracle"],
    )
    reply = await client_bus.request(
        keys.FUSION_CONFIRM.key("c0", "main"), keys.FUSION_CONFIRM, request, TIMEOUT
    )
    # The scene as reset: nothing is stacked, the sponge is not held, so the grasp is what is unfinished.
    assert reply.confirmed is False and reply.unfinished_stage == 0, reply.reason
    assert list(reply.answers) == ["oracle"] and not reply.answers["oracle"].complete
    assert reply.views == [1, 4, 7] and reply.images and reply.images[0].png.startswith(b"\x89PNG")
    assert reply.evaluators[0].ok and reply.evaluators[0].calls == 1


# ------------------------------------------------------------------------------ a whole episode, a VLM
async def vlm_episode(
    start_service, config: ProjectConfig, tmp_path, fake: FakeModel, max_steps: int, **control: Any
) -> dict[str, Any]:
    """One sponge_stacking episode through every service in this process, judged by one VLM evaluator whose
    answers ``fake`` gives behind a local OpenAI-compatible server; ``control``: [control] settings."""
    server = await started(OpenAIChat, {"fake": fake})
    try:
        data = config.model_dump()
        data["evaluators"] = [table(server, tmp_path, name="vlm", timeout_s=30.0)]
        data["planner"]["max_steps"] = max_steps
        data["control"].update(control)
        return await whole_system_episode(start_service, ProjectConfig.model_validate(data))
    finally:
        await server.stop()


class DoneTooSoon(FakeModel):
    """A model that signals the task complete at every step and, asked to look again, says the sponge is not even
    grasped yet (stage 1 of 2): a false completion, as a VLM judging a segment's drawn end can give."""

    def generate(
        self, seen: Seen, images: list[bytes], schema: dict[str, Any] | None, limit: int | None
    ) -> Generated:
        if schema is not None and "views" not in schema.get("properties", {}):
            text = json.dumps(
                {"task_complete": False, "unfinished_stage": 1, "reason": "the sponge is on the table"}
            )
        else:
            answer = json.loads(default_answer(seen, schema))
            text = json.dumps({**answer, "task_complete": True})
        return Generated(text, "stop", tokens(text))


@pytest.mark.parametrize("confirm", [True, False], ids=["confirmed-by-looking", "paper-ends-on-the-signal"])
async def test_a_false_completion_is_refused_and_the_episode_goes_on(
    start_service, config, tmp_path, confirm
):
    record = await vlm_episode(start_service, config, tmp_path, DoneTooSoon(), 3, confirm_completion=confirm)
    first = record["steps"][0]
    if not confirm:  # the paper's loop: the signal ends the episode, and the world says it is not done
        assert len(record["steps"]) == 1 and record["status"] == "failed", record["reason"]
        assert "signalled completion but the task is not achieved" in record["reason"]
        assert first["confirmation"] == {}
        return
    assert record["status"] == "failed" and "step limit of 3 reached" in record["reason"], record["reason"]
    assert len(record["steps"]) == 3  # refused every time: the episode went on, back in the grasp stage
    for repeat, step in enumerate(record["steps"], start=1):
        check = step["confirmation"]
        assert check["verdict"] == "refused" and check["stage"] == 0 and check["repeat"] == repeat, check
        assert check["answers"] == {
            "vlm": {"complete": False, "unfinished_stage": 0, "reason": "the sponge is on the table"}
        }
        assert check["calls"] == 1 and check["cost_usd"] > 0 and "confirm" in step["images"]
        assert "the completion check refused it, back to stage grasp" in step["outcome"]
        assert step["stage"] == 0
    # The check's calls are the step's and the episode's cost: one assessment round more per step.
    assert record["vlm_calls"] == sum(s["vlm_calls"] for s in record["steps"])
    assert np.isclose(
        record["cost_usd"],
        sum(
            sum(e["cost_usd"] for e in s["evaluators"]) + s["confirmation"]["cost_usd"]
            for s in record["steps"]
        ),
    )
