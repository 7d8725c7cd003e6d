"""The parsing chain on a corpus of bad model outputs: what is repaired, what is refused and why, and that nothing
a model writes makes the parser raise."""

from __future__ import annotations

import json
import random

import pytest

from services.evaluator import parsing
from services.evaluator.prompts import Expectation

ASSESS = Expectation(prompt="structured", kind="assess", views=(1, 4, 7), ids=(1, 2, 3))
SINGLE = Expectation(prompt="structured", kind="view", views=(5,), ids=(1, 2, 3))
HOLISTIC = Expectation(prompt="holistic", kind="assess", views=(1, 4), ids=(2, 5))
PIVOT = Expectation(prompt="pivot", kind="assess", views=(1,), ids=(1, 2, 3, 4, 5))


def candidate(cid, safety=8, alignment=7, efficiency=6, plausibility=9):
    return {
        "id": cid,
        "safety": safety,
        "task_alignment": alignment,
        "efficiency": efficiency,
        "physical_plausibility": plausibility,
    }


def answer(views=(1, 4, 7), ids=(1, 2, 3), **signals):
    return {
        "views": [
            {"view": v, "view_clarity": 6 + k, "candidates": [candidate(i, safety=2 + i + k) for i in ids]}
            for k, v in enumerate(views)
        ],
        "gripper": signals.get("gripper", "close"),
        "stage_transition": signals.get("stage_transition", True),
        "task_complete": signals.get("task_complete", False),
    }


GOOD = json.dumps(answer())
GOOD_PRETTY = json.dumps(answer(), indent=2)


def edited(edit) -> str:
    data = answer()
    edit(data)
    return json.dumps(data)


def _set(path, value):
    def edit(data):
        node = data
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value

    return edit


def _drop(path):
    def edit(data):
        node = data
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]

    return edit


# ------------------------------------------------------------------------------------ usable after repair
REPAIRABLE = [
    pytest.param(GOOD, id="clean"),
    pytest.param("```json\n" + GOOD_PRETTY + "\n```", id="json-fence"),
    pytest.param("```\n" + GOOD_PRETTY + "\n```", id="bare-fence"),
    pytest.param("```json\n" + GOOD_PRETTY, id="unclosed-fence"),
    pytest.param(
        "Here is my assessment:\n" + GOOD_PRETTY + "\nLet me know if you need more.", id="prose-around"
    ),
    pytest.param("Scores for the {candidates} below.\n" + GOOD, id="braces-in-prose-before"),
    pytest.param(GOOD_PRETTY.replace("}\n", "},\n").replace("]\n", "],\n"), id="trailing-commas"),
    pytest.param(
        GOOD.replace('"', "'").replace("true", "True").replace("false", "False"), id="single-quotes-python"
    ),
    pytest.param(GOOD_PRETTY.replace('"gripper"', '// my pick\n  "gripper"'), id="line-comment"),
    pytest.param(
        GOOD.replace('"task_complete"', "task_complete").replace('"gripper"', "gripper"), id="bare-keys"
    ),
    pytest.param(GOOD.replace('"close"', "close"), id="bare-word-value"),
    pytest.param(
        GOOD.replace('"safety": 3', '"safety": "3"').replace('"view_clarity": 6', '"view_clarity": "6/10"'),
        id="numbers-as-strings",
    ),
    pytest.param(GOOD.replace('"id": 2', '"id": "T2"'), id="ids-as-labels"),
    pytest.param(GOOD.replace('"view": 4', '"view": "View 4"'), id="view-as-label"),
    pytest.param(GOOD.replace('"stage_transition": true', '"stage_transition": "yes"'), id="boolean-as-word"),
    pytest.param(GOOD.replace('"close"', '"Closed"'), id="gripper-spelling"),
    pytest.param(
        GOOD.replace('"task_alignment"', '"alignment"').replace('"physical_plausibility"', '"plausibility"'),
        id="short-criterion-names",
    ),
    pytest.param(
        edited(
            _set(
                ["views", 0, "candidates"],
                {f"T{i}": {k: v for k, v in candidate(i).items() if k != "id"} for i in (1, 2, 3)},
            )
        ),
        id="candidates-as-map",
    ),
    pytest.param("\ufeff  " + GOOD + "  \n", id="bom-and-whitespace"),
]


@pytest.mark.parametrize("text", REPAIRABLE)
def test_near_json_is_repaired_into_a_fully_valid_answer(text):
    parsed = parsing.parse_answer(text, ASSESS)
    assert parsed.ok, parsed.errors
    assert sorted(parsed.views) == [1, 4, 7]
    for view in parsed.views.values():
        assert view.valid and [s.id for s in view.scores] == [1, 2, 3]
        assert all(1 <= v <= 10 for s in view.scores for v in s.as_vector())
    assert parsed.signals is not None and parsed.signals.gripper == "close"
    assert parsed.signals.stage_transition is True and parsed.signals.task_complete is False


def test_repaired_values_keep_their_meaning():
    text = GOOD.replace('"safety": 3', '"safety": "3"').replace('"view_clarity": 6', '"view_clarity": "6/10"')
    parsed = parsing.parse_answer(text, ASSESS)
    assert parsed.views[1].clarity == 6.0
    assert parsed.views[1].scores[0].safety == 3.0
    assert parsing.parse_answer(GOOD.replace("}]", "},]"), ASSESS).repaired
    assert not parsing.parse_answer(GOOD, ASSESS).repaired


# -------------------------------------------------------------------------------------- refused views
BROKEN_VIEWS = [
    pytest.param(
        edited(lambda d: d["views"][1]["candidates"].pop()), {4: "no scores for T3"}, id="missing-id"
    ),
    pytest.param(
        edited(lambda d: d["views"][0]["candidates"].append(candidate(9))),
        {1: "T9 is not a drawn candidate"},
        id="extra-id",
    ),
    pytest.param(
        edited(lambda d: d["views"][2]["candidates"].append(candidate(2))),
        {7: "T2 appears twice"},
        id="duplicate-id",
    ),
    pytest.param(
        edited(_set(["views", 1, "candidates", 1, "safety"], 11)),
        {4: "T2: safety is 11, expected 1 to 10"},
        id="above-range",
    ),
    pytest.param(
        edited(_set(["views", 0, "candidates", 0, "efficiency"], 0)),
        {1: "T1: efficiency is 0, expected 1 to 10"},
        id="below-range",
    ),
    pytest.param(
        edited(_set(["views", 0, "candidates", 2, "task_alignment"], -3)),
        {1: "task_alignment is -3"},
        id="negative",
    ),
    pytest.param(
        edited(_set(["views", 2, "view_clarity"], 12)),
        {7: "view_clarity is 12, expected 0 to 10"},
        id="clarity-range",
    ),
    pytest.param(
        edited(_drop(["views", 2, "view_clarity"])), {7: "view_clarity is missing"}, id="clarity-missing"
    ),
    pytest.param(
        edited(_set(["views", 0, "candidates", 0, "safety"], True)),
        {1: "safety must be a number"},
        id="boolean-as-score",
    ),
    pytest.param(
        edited(_set(["views", 0, "candidates", 0, "safety"], "high")),
        {1: "safety must be a number from 1 to 10, got 'high'"},
        id="word-as-score",
    ),
    pytest.param(GOOD.replace('"safety": 3', '"safety": NaN', 1), {1: "safety must be a number"}, id="nan"),
    pytest.param(
        edited(_drop(["views", 1, "candidates", 0, "physical_plausibility"])),
        {4: "T1: physical_plausibility is missing"},
        id="criterion-missing",
    ),
    pytest.param(edited(lambda d: d["views"].pop(1)), {4: "view 4: no entry"}, id="view-missing"),
    pytest.param(
        edited(_set(["views", 1, "candidates"], "all good")),
        {4: "candidates must be a list"},
        id="candidates-not-list",
    ),
    pytest.param(
        edited(lambda d: d["views"][0]["candidates"].append("T4 is best")),
        {1: "a candidate entry is 'T4 is best'"},
        id="string-entry",
    ),
]


@pytest.mark.parametrize(("text", "bad"), BROKEN_VIEWS)
def test_a_view_with_wrong_content_is_refused_with_a_reason_and_the_others_stay_usable(text, bad):
    parsed = parsing.parse_answer(text, ASSESS)
    assert not parsed.ok
    for view, reason in bad.items():
        assert view not in parsed.views
        assert any(reason in e for e in parsed.view_errors[view]), parsed.view_errors
    assert sorted(parsed.views) == sorted(set(ASSESS.views) - set(bad))
    assert parsed.signals is not None  # the global signals were fine


def test_an_extra_view_is_reported_but_the_asked_views_stay_usable():
    data = answer(views=(1, 4, 7, 8))
    parsed = parsing.parse_answer(json.dumps(data), ASSESS)
    assert sorted(parsed.views) == [1, 4, 7]
    assert any("view 8 was not asked for" in e for e in parsed.global_errors)
    assert not parsed.ok


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        pytest.param(
            GOOD.replace('"close"', '"grab"'),
            'gripper must be one of "open", "close", "none", got \'grab\'',
            id="gripper-enum",
        ),
        pytest.param(edited(_drop(["gripper"])), "gripper is missing", id="gripper-missing"),
        pytest.param(
            GOOD.replace('"task_complete": false', '"task_complete": "maybe"'),
            "task_complete must be true or false",
            id="flag-word",
        ),
        pytest.param(edited(_drop(["stage_transition"])), "stage_transition is missing", id="flag-missing"),
    ],
)
def test_bad_global_signals_are_refused_while_the_views_stay_usable(text, reason):
    parsed = parsing.parse_answer(text, ASSESS)
    assert parsed.signals is None and not parsed.ok
    assert any(reason in e for e in parsed.global_errors), parsed.global_errors
    assert sorted(parsed.views) == [1, 4, 7]


# ---------------------------------------------------------------------------------------- no answer
@pytest.mark.parametrize(
    ("text", "reason"),
    [
        pytest.param("", "the answer was empty", id="empty"),
        pytest.param("   \n\t ", "the answer was empty", id="whitespace"),
        pytest.param("I'm sorry, but I can't help with that.", "holds no JSON object", id="refusal-prose"),
        pytest.param("All candidates look fine to me.", "holds no JSON object", id="prose-only"),
        pytest.param("{{{{ ::: }", "does not parse", id="garbage-braces"),
        pytest.param(GOOD[:40], "", id="truncated-early"),
        pytest.param(json.dumps({"result": "ok"}), "views is missing", id="wrong-object"),
        pytest.param(
            json.dumps({"views": 3, "gripper": "none", "stage_transition": False, "task_complete": False}),
            "views must be a list",
            id="views-not-list",
        ),
    ],
)
def test_text_without_a_usable_object_invalidates_every_view(text, reason):
    parsed = parsing.parse_answer(text, ASSESS)
    assert not parsed.views and not parsed.ok
    assert sorted(parsed.view_errors) == [1, 4, 7]
    assert any(reason in e for e in parsed.errors), parsed.errors


def test_an_answer_cut_off_keeps_the_views_it_completed():
    text = GOOD[: GOOD.index('{"view": 7')] + '{"view": 7, "view_clarity": 8, "candidates": [{"id": 1, "saf'
    parsed = parsing.parse_answer(text, ASSESS)
    assert sorted(parsed.views) == [1, 4]
    assert 7 in parsed.view_errors and parsed.signals is None


def test_refusals_in_prose_are_told_apart_from_answers():
    assert parsing.detect_refusal("I'm sorry, but I cannot help with identifying that.")
    assert parsing.detect_refusal("I am unable to assess these images.")
    assert parsing.detect_refusal(GOOD) is None
    assert parsing.detect_refusal("Sorry for the delay: " + GOOD) is None
    assert parsing.detect_refusal("T3 looks best.") is None


def test_the_parser_never_raises_on_any_prefix_or_mutation_of_an_answer():
    rng = random.Random(5)
    text = GOOD_PRETTY
    for end in range(0, len(text), 9):
        parsing.parse_answer(text[:end], ASSESS)
    alphabet = "{}[],:\"' \n0123456789.-abcTtrueflsNn/\\`"
    for _ in range(300):
        chars = list(text)
        for _ in range(rng.randint(1, 8)):
            k = rng.randrange(len(chars))
            op = rng.random()
            if op < 0.4:
                chars[k] = rng.choice(alphabet)
            elif op < 0.7:
                del chars[k]
            else:
                chars.insert(k, rng.choice(alphabet))
        parsed = parsing.parse_answer("".join(chars), ASSESS)
        for view in parsed.views.values():  # whatever survives is fully valid
            assert [s.id for s in view.scores] == [1, 2, 3]
            assert 0 <= view.clarity <= 10


# ------------------------------------------------------------------------------------ other shapes
def test_a_single_view_answer_may_come_without_the_views_wrapper():
    flat = {"view_clarity": 7, "candidates": [candidate(i) for i in (1, 2, 3)], "gripper": "none"}
    flat |= {"stage_transition": False, "task_complete": False}
    parsed = parsing.parse_answer(json.dumps(flat), SINGLE)
    assert parsed.ok and list(parsed.views) == [5] and parsed.views[5].clarity == 7


def test_holistic_answers_fill_all_four_criteria_with_the_one_score():
    data = {
        "views": [
            {"view": 1, "view_clarity": 5, "candidates": [{"id": 2, "score": 7}, {"id": 5, "score": "4"}]},
            {"view": 4, "view_clarity": 9, "candidates": [{"id": 2, "score": 3}, {"id": 5, "score": 12}]},
        ],
        "gripper": "none",
        "stage_transition": False,
        "task_complete": False,
    }
    parsed = parsing.parse_answer(json.dumps(data), HOLISTIC)
    assert list(parsed.views[1].scores[0].as_vector()) == [7, 7, 7, 7]
    assert list(parsed.views[1].scores[1].as_vector()) == [4, 4, 4, 4]
    assert any("T5: score is 12" in e for e in parsed.view_errors[4])


@pytest.mark.parametrize(
    ("picks", "valid", "reason"),
    [
        pytest.param([3, 1], True, "", id="ranked"),
        pytest.param(["T4"], True, "", id="label"),
        pytest.param(2, True, "", id="scalar"),
        pytest.param([7], False, "pick 7 is not one of the candidates", id="unknown-id"),
        pytest.param([2, 2], False, "T2 is picked twice", id="duplicate"),
        pytest.param([1, 2, 3, 4], False, "4 picks, at most 3 allowed", id="too-many"),
        pytest.param([], False, "picks must be a non-empty list", id="empty"),
    ],
)
def test_pivot_picks_are_drawn_ids_best_first_and_at_most_three(picks, valid, reason):
    data = {"views": [{"view": 1, "view_clarity": 6, "picks": picks}], "gripper": "open"}
    data |= {"stage_transition": True, "task_complete": True}
    parsed = parsing.parse_answer(json.dumps(data), PIVOT)
    assert (1 in parsed.views) is valid
    if valid:
        assert parsed.views[1].picks[0] == (
            picks if isinstance(picks, int) else int(str(picks[0]).lstrip("T"))
        )
    else:
        assert any(reason in e for e in parsed.view_errors[1]), parsed.view_errors


ALIGN = Expectation(prompt="structured", kind="assess", views=(1, 4), ids=(1, 2), relation="align")
TILT = Expectation(prompt="holistic", kind="assess", views=(2,), ids=(1, 2), relation="tilt")


def _oriented(relations: list[object], expect: Expectation) -> str:
    data = answer(views=expect.views, ids=expect.ids)
    for view, relation in zip(data["views"], relations, strict=True):
        if expect.prompt == "holistic":
            view["candidates"] = [{"id": c["id"], "score": 6} for c in view["candidates"]]
        if relation is not None:
            view["orientation"] = relation
    return json.dumps(data)


def test_an_orientation_stage_answer_carries_the_relation_in_every_view():
    text = _oriented(
        [{"object_axis": "+x", "target_axis": "-y"}, {"object_axis": "Y", "target": "\u2212x axis"}], ALIGN
    )
    parsed = parsing.parse_answer(text, ALIGN)
    assert parsed.ok, parsed.errors
    first, second = parsed.views[1].relation, parsed.views[4].relation
    assert (first.kind, first.object_axis, first.target_axis, first.yaw_offset_deg) == (
        "align",
        "+x",
        "-y",
        270,
    )
    assert (second.object_axis, second.target_axis, second.yaw_offset_deg) == ("+y", "-x", 90)
    tilt = parsing.parse_answer(_oriented([{"tilt_deg": "108°"}], TILT), TILT)
    assert tilt.ok, tilt.errors
    assert tilt.views[2].relation.kind == "tilt" and tilt.views[2].relation.tilt_deg == 108


@pytest.mark.parametrize(
    ("relations", "expect", "message"),
    [
        pytest.param([None, {"object_axis": "+x", "target_axis": "+y"}], ALIGN, "view 1: orientation is missing",
                     id="missing"),
        pytest.param([{"object_axis": "+z", "target_axis": "+y"}, {"object_axis": "+x", "target_axis": "+y"}], ALIGN,
                     "view 1: orientation.object_axis must be one of", id="not-in-vocabulary"),
        pytest.param([{"object_axis": "+x"}, {"object_axis": "+x", "target_axis": "+y"}], ALIGN,
                     "view 1: orientation.target_axis is missing", id="half-a-relation"),
        pytest.param(["turn it left", {"object_axis": "+x", "target_axis": "+y"}], ALIGN,
                     "view 1: orientation must be an object", id="prose"),
        pytest.param([{"tilt_deg": 270}], TILT, "view 2: orientation.tilt_deg is 270, expected 0 to 180",
                     id="tilt-out-of-range"),
        pytest.param([{"tilt_deg": "a lot"}], TILT, "orientation.tilt_deg must be a number", id="tilt-not-a-number"),
    ],
)  # fmt: skip
def test_an_invalid_relation_makes_its_view_invalid_with_an_error_for_the_reask(relations, expect, message):
    parsed = parsing.parse_answer(_oriented(relations, expect), expect)
    assert not parsed.ok
    bad = expect.views[0]
    assert bad not in parsed.views and any(message in e for e in parsed.view_errors[bad]), parsed.errors
    for other in expect.views[1:]:
        assert other in parsed.views  # the other view is still usable


def test_a_relation_in_a_stage_that_asks_none_is_ignored():
    text = _oriented([{"object_axis": "+x", "target_axis": "+y"}, None, None], ASSESS)
    parsed = parsing.parse_answer(text, ASSESS)
    assert parsed.ok and all(v.relation is None for v in parsed.views.values())
