"""Stages that go back (issue 30 §2): from the second stage on the evaluators are asked whether an earlier stage's
result no longer holds; most of them naming one sends the loop back there. The oracle's answer from the state, the
VLM's question, form and parsing, fusion's majority, and a whole episode against a local VLM server, with the
paper's loop (stages only advance) one setting away."""

from __future__ import annotations

import json
from typing import Any

import pytest

from services.evaluator.completion import lost_precondition
from services.evaluator.parsing import parse_answer
from services.evaluator.prompts import load_template, render
from services.fusion.fuse import vote
from shared import tasks
from shared.config import PROJECT_ROOT
from shared.messages import AssessRequest, Segment, Signals

from .conftest import twin_after
from .test_completion import vlm_episode
from .vlm_servers import FakeModel, Generated, Seen, default_answer, tokens

PROMPTS = PROJECT_ROOT / "configs" / "prompts"
TAPE = tasks.load_task("tape_stacking")  # grasp_red, place_red, grasp_blue, place_blue


# ------------------------------------------------------------------------------------------- the oracle
def test_the_oracle_sees_a_dropped_object_and_a_placed_one_knocked_off_and_nothing_in_a_sound_state():
    scene = TAPE.reset(0)
    for done in range(len(TAPE.stages)):  # the reference solution's state at the start of every stage: sound
        twin = twin_after("tape_stacking", 0, done)
        try:
            assert lost_precondition(TAPE, done, scene, twin.snapshot()) is None, done
        finally:
            twin.close()
    twin = twin_after("tape_stacking", 0, 2)  # the red roll placed on the holder, released
    try:
        placed = twin.snapshot()
    finally:
        twin.close()
    knocked = placed.model_copy(deep=True)
    red = next(b for b in knocked.bodies if b.name == "red_tape")
    red.position = (red.position[0] + 0.15, red.position[1], red.position[2] - 0.05)  # off the holder
    assert lost_precondition(TAPE, 2, scene, knocked) == 0  # grasping the blue one: the red one first again
    # Placing the red roll (stage 1) while it is not in the gripper: it was dropped, grasp it again.
    dropped = placed.model_copy(update={"attached": None})
    assert lost_precondition(TAPE, 1, scene, dropped) == 0
    assert lost_precondition(TAPE, 0, scene, knocked) is None  # the first stage has nothing before it


# ------------------------------------------------------------------------------------------ the VLM side
def _question(stage: int, with_stages: bool = True) -> AssessRequest:
    segment = Segment(
        id=1, waypoints=[[0.0, 0.0, 1.0], [0.0, 0.01, 1.0]], orientations=[[1.0, 0.0, 0.0, 0.0]] * 2
    )
    return AssessRequest(
        episode_id="ep",
        step=2,
        version=3,
        kind="assess",
        task=TAPE.context(stage, with_stages=with_stages),
        segments=[segment],
        views=[1],
    )


def test_the_question_is_asked_from_the_second_stage_on_by_a_template_that_asks_it():
    v3, v2 = (
        load_template(PROMPTS, "structured-v3", "structured"),
        load_template(PROMPTS, "structured-v2", "structured"),
    )
    assert v3.precondition and not v2.precondition
    asked = render(v3, _question(2))
    assert asked.expectation.earlier_stages == 2
    assert "1. grasp_red" in asked.user and "2. place_red" in asked.user and "back_to_stage" in asked.user
    assert asked.schema["properties"]["back_to_stage"] == {"type": "integer", "minimum": 0, "maximum": 2}
    for prompt in (
        render(v3, _question(0)),
        render(v2, _question(2)),
        render(v3, _question(2, with_stages=False)),
    ):
        assert prompt.expectation.earlier_stages == 0 and "back_to_stage" not in prompt.schema["properties"]
        assert "back_to_stage" not in prompt.user


@pytest.mark.parametrize(
    ("back", "regress", "error"),
    [(0, None, None), (2, 1, None), ("stage 1", 0, None), (3, None, "back_to_stage"), (None, None, None)],
)
def test_back_to_stage_is_parsed_as_an_earlier_stage_or_refused(back, regress, error):
    expect = render(load_template(PROMPTS, "structured-v3", "structured"), _question(2)).expectation
    answer: dict[str, Any] = {
        "views": [
            {
                "view": 1,
                "view_clarity": 7,
                "candidates": [
                    {"id": 1, "safety": 9, "task_alignment": 5, "efficiency": 6, "physical_plausibility": 8}
                ],
            }
        ],
        "gripper": "none",
        "stage_transition": False,
        "task_complete": False,
    }
    if back is not None:  # left out: read as 0, nothing undone
        answer["back_to_stage"] = back
    parsed = parse_answer(json.dumps(answer), expect)
    if error is None:
        assert parsed.signals is not None and parsed.signals.regress_to == regress
    else:
        assert parsed.signals is None and any(error in e for e in parsed.global_errors)


def test_fusion_goes_back_only_when_most_evaluators_name_the_same_stage():
    assert vote([Signals(regress_to=0), Signals(regress_to=0), Signals()]).regress_to == 0
    assert vote([Signals(regress_to=0), Signals(regress_to=1), Signals()]).regress_to is None
    assert vote([Signals(regress_to=0), Signals()]).regress_to is None  # one of two is not a majority


# ------------------------------------------------------------------------------ a whole episode, a VLM
class UndoneAtPlace(FakeModel):
    """A model that ends the grasp stage at once and, asked in the placing stage whether an earlier stage's result
    no longer holds, says the grasp is undone (the sponge is not in the gripper: it never was)."""

    def generate(
        self, seen: Seen, images: list[bytes], schema: dict[str, Any] | None, limit: int | None
    ) -> Generated:
        answer = json.loads(default_answer(seen, schema))
        view = schema["properties"]["views"]["items"]["properties"] if schema else {}
        if "orientation" in view:  # the placing stage asks how the sponge turns to the blue one
            for entry in answer["views"]:
                entry["orientation"] = {"object_axis": "+x", "target_axis": "+x"}
        if schema is not None and "back_to_stage" in schema["properties"]:
            answer["back_to_stage"] = 1
        else:
            answer["stage_transition"] = True
        text = json.dumps(answer)
        return Generated(text, "stop", tokens(text))


@pytest.mark.parametrize("regression", [True, False], ids=["goes-back", "paper-only-advances"])
async def test_an_earlier_stage_seen_undone_sends_the_loop_back_to_it(
    start_service, config, tmp_path, regression
):
    record = await vlm_episode(
        start_service, config, tmp_path, UndoneAtPlace(), 4, stage_regression=regression
    )
    assert "step limit of 4 reached" in record["reason"], record["reason"]
    stages = [s["stage"] for s in record["steps"]]
    outcomes = [s["outcome"] for s in record["steps"]]
    if not regression:  # the paper's loop: the stage only advances, and nobody is asked
        assert stages == [0, 1, 1, 1] and not any(o.startswith("stage regressed") for o in outcomes)
        return
    assert stages == [0, 1, 0, 1], outcomes
    assert outcomes[1].startswith("stage regressed") and "time 1 for that stage" in outcomes[1]
    assert outcomes[3].startswith("stage regressed") and "time 2 for that stage" in outcomes[3]
    assert record["steps"][1]["signals"]["regress_to"] == 0
    assert not record["steps"][1]["validation"]  # nothing moved on a regressed step
