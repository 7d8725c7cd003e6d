"""Prompt templates (versioned files in ``configs/prompts/``), the answer format and the strict JSON schema.

A template file answers one prompt kind (``structured``, ``holistic`` or ``pivot``) and holds the instructions
(``system``), the two request shapes (``view``: one view, for view ranking; ``assess``: the active views side by
side, answered per view) and the follow-up that carries validation errors (``reask``). Its ``version`` is its file
name, so changed wording means a new file and every reply records the version it answered (``template_version``).

Placeholders (``string.Template``: ``$name``): ``$instruction``, ``$task``, ``$stage_number``, ``$stage_count``,
``$stage_name``, ``$stage_description``, ``$candidates`` (one ``T<id>: <colour>`` line per candidate), ``$ids``,
``$count``, ``$max_picks``, ``$view`` (``view`` shape), ``$views`` and ``$view_count`` (``assess`` shape),
``$marks`` (which object each Set-of-Mark number marks, one ``<number>: <object>`` line each; a sentence saying so
when none are drawn), ``$relation`` (the orientation question of an orientation-sensitive stage, with its
vocabulary; empty otherwise), ``$precondition`` (from the second stage on: the earlier stages, and whether one's
result no longer holds, answered as ``back_to_stage``; empty in the first stage; a template without it is not asked,
as the v2 templates are not), ``$inset`` (what the framed detail insets of a view show, when the views carry any
(``AssessRequest.insets``: one inset or up to that many, each worded as ``inset_text`` says); empty otherwise; a v3 template cannot describe the inset, so an evaluator whose templates
lack it refuses to start while ``[render.inset]`` is on), ``$format`` (the answer's JSON form, generated here), ``$errors`` (``reask`` only).

The schema is built here, not in the file: it depends on the request's views and candidate ids (enums), and strict
structured output needs every property required, ``additionalProperties: false`` and per-candidate scores as an
array of objects with an ``id`` enum (a map keyed by id cannot be strict). The JSON field names below are part of
the template contract: change them only together with a new template version.
"""

from __future__ import annotations

import string
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

from shared import palette
from shared.config import read_toml
from shared.errors import ConfigError
from shared.messages import AXES, CRITERIA, AssessRequest, Gripper, PromptKind, RelationKind

SHAPES = ("view", "assess")
# The JSON key the model answers each criterion with (the wording a model reads best), in the paper's order.
ANSWER_KEYS: dict[str, str] = dict(
    zip(CRITERIA, ("safety", "task_alignment", "efficiency", "physical_plausibility"), strict=True)
)
GRIPPER: tuple[str, ...] = get_args(Gripper)
MAX_PICKS = 3
REQUIRED_KEYS = ("version", "prompt", "system", "view", "assess", "reask")
PLACEHOLDERS = {
    "instruction",
    "task",
    "stage_number",
    "stage_count",
    "stage_name",
    "stage_description",
    "candidates",
    "ids",
    "count",
    "max_picks",
    "view",
    "views",
    "view_count",
    "format",
    "errors",
    "marks",
    "relation",
    "precondition",
    "inset",
}
TILT_RANGE = (0, 180)  # degrees from upright a tilt relation may name
# What ``$inset`` says when the views carry the detail inset (shared/inset.py, services/render/overlay.py): it
# follows the sentence that describes the drawing, so without an inset a v4 template reads as v3 word for word.
INSET_TEXT = (
    ' A view may also carry a framed inset in one corner, captioned "detail xN": the region around the gripper '
    "seen through the same camera N times closer, with a scale bar; it shows the same candidates in the same "
    "colours, labelled with the same ids where they end inside it."
)
# With more than one inset a view ([render.inset] count): each its own N, for moves of a different length.
INSETS_TEXT = (
    ' A view may also carry up to $most framed insets in its corners, each captioned "detail xN": the region '
    "around the gripper seen through the same camera N times closer (each inset its own N, for moves of a different "
    "length), with a scale bar; they show the same candidates in the same colours, labelled with the same ids where "
    "they end inside them."
)
NUMBER_WORDS = {2: "two", 3: "three"}


def inset_text(insets: int) -> str:
    """What ``$inset`` says for views that carry up to ``insets`` detail insets (0: nothing)."""
    if insets <= 0:
        return ""
    if insets == 1:
        return INSET_TEXT
    return string.Template(INSETS_TEXT).substitute(most=NUMBER_WORDS.get(insets, str(insets)))


@dataclass(frozen=True)
class Template:
    version: str
    prompt: PromptKind
    system: string.Template
    view: string.Template
    assess: string.Template
    reask: string.Template
    path: Path

    def uses(self, placeholder: str) -> bool:
        """Whether either request shape (``view``, ``assess``) contains ``$placeholder``."""
        return any(placeholder in part.get_identifiers() for part in (self.view, self.assess))

    @property
    def describes_inset(self) -> bool:
        """Whether this template says what the detail inset shows (``$inset``): it must, when one is drawn."""
        return self.uses("inset")

    @property
    def precondition(self) -> bool:
        """Whether this template asks if an earlier stage's result no longer holds (``$precondition``)."""
        return self.uses("precondition")


@dataclass(frozen=True)
class Expectation:
    """What a usable answer must contain: one entry per asked view, every drawn id and no other."""

    prompt: PromptKind
    kind: Literal["view", "assess"]
    views: tuple[int, ...]
    ids: tuple[int, ...]
    relation: RelationKind | None = None  # the orientation relation every view entry must give (None: none)
    earlier_stages: int = (
        0  # back_to_stage is asked, 0 .. this (0: not asked: the first stage, or a v2 template)
    )

    @property
    def max_picks(self) -> int:
        return min(MAX_PICKS, len(self.ids))


@dataclass(frozen=True)
class RenderedPrompt:
    template: Template
    system: str
    user: str
    schema: dict[str, Any]
    expectation: Expectation
    context: dict[str, str]

    @property
    def version(self) -> str:
        return self.template.version

    def reask(self, errors: list[str]) -> str:
        return reask_text(self.template.reask, self.context, errors)


def reask_text(reask: string.Template, context: dict[str, str], errors: list[str]) -> str:
    """The follow-up question that carries an unusable answer's validation errors."""
    listed = "\n".join(f"- {e}" for e in errors) or "- the answer was not usable"
    return reask.substitute(context, errors=listed)


def check_placeholders(
    template: string.Template, path: Path, key: str, known: set[str] = PLACEHOLDERS
) -> None:
    """Every ``$name`` of ``template`` is one of ``known``; a stray ``$`` or an unknown name names file and key."""
    unknown = set()
    for match in template.pattern.finditer(template.template):
        name = match.group("named") or match.group("braced")
        if match.group("invalid") is not None:
            raise ConfigError(
                f"{path}: {key}: a '$' that starts no placeholder (write '$$' for a dollar sign)"
            )
        if name and name not in known:
            unknown.add(name)
    if unknown:
        raise ConfigError(f"{path}: {key}: unknown placeholders {sorted(unknown)} (known: {sorted(known)})")


def read_template_file(
    directory: Path, version: str, prompt: str, required: tuple[str, ...]
) -> tuple[Path, dict[str, str]]:
    """``<directory>/<version>.toml`` checked: the ``required`` strings present and nothing unknown, its ``version``
    its file name, its ``prompt`` the kind it is configured for; errors name the file and the key."""
    path = directory / f"{version}.toml"
    data = read_toml(path)
    for key in required:
        if not isinstance(data.get(key), str) or not data[key].strip():
            raise ConfigError(f"{path}: {key}: a non-empty string is required")
    extra = sorted(set(data) - set(required) - {"description"})
    if extra:
        raise ConfigError(f"{path}: unknown keys {extra}")
    if data["version"] != version:
        raise ConfigError(f"{path}: version: {data['version']!r} must equal the file name {version!r}")
    if data["prompt"] != prompt:
        raise ConfigError(
            f"{path}: prompt: this template answers {data['prompt']!r}, configured for {prompt!r}"
        )
    return path, data


def load_template(directory: Path, version: str, prompt: PromptKind) -> Template:
    """Read and check ``<directory>/<version>.toml``; errors name the file and the key."""
    path, data = read_template_file(directory, version, prompt, REQUIRED_KEYS)
    parts = {key: string.Template(data[key].strip()) for key in ("system", "view", "assess", "reask")}
    for key, template in parts.items():
        check_placeholders(template, path, key)
    for key in SHAPES:
        if "$format" not in data[key] and "${format}" not in data[key]:
            raise ConfigError(f"{path}: {key}: must contain $format (servers without a schema need the form)")
    if "$errors" not in data["reask"] and "${errors}" not in data["reask"]:
        raise ConfigError(f"{path}: reask: must contain $errors")
    return Template(version=version, prompt=prompt, path=path, **parts)


# --------------------------------------------------------------------------------------- answer form
def _relation_example(relation: RelationKind | None) -> str:
    if relation == "align":
        axes = " | ".join(f'"{a}"' for a in AXES)
        return f', "orientation": {{"object_axis": {axes}, "target_axis": {axes}}}'
    if relation == "tilt":
        return f', "orientation": {{"tilt_deg": <number {TILT_RANGE[0]}-{TILT_RANGE[1]}>}}'
    return ""


def _view_example(
    prompt: PromptKind, view: int, ids: tuple[int, ...], max_picks: int, relation: RelationKind | None = None
) -> str:
    extra = _relation_example(relation)
    if prompt == "pivot":
        return (
            f'    {{"view": {view}, "view_clarity": <number 0-10>{extra}, '
            f'"picks": [<up to {max_picks} candidate ids, best first>]}}'
        )
    if prompt == "holistic":
        rows = [f'        {{"id": {i}, "score": <integer 1-10>}}' for i in ids]
    else:
        fields = ", ".join(f'"{c}": <integer 1-10>' for c in ANSWER_KEYS.values())
        rows = [f'        {{"id": {i}, {fields}}}' for i in ids]
    body = ",\n".join(rows)
    return f'    {{"view": {view}, "view_clarity": <number 0-10>{extra}, "candidates": [\n{body}\n    ]}}'


def answer_format(expectation: Expectation) -> str:
    """The JSON form spelled out for this request's views and ids (what a server without a schema relies on)."""
    entries = ",\n".join(
        _view_example(expectation.prompt, v, expectation.ids, expectation.max_picks, expectation.relation)
        for v in expectation.views
    )
    back = (
        f', "back_to_stage": <0, or the number 1-{expectation.earlier_stages} of an earlier stage undone>'
        if expectation.earlier_stages
        else ""
    )
    return (
        '{"views": [\n'
        f"{entries}\n"
        '  ],\n  "gripper": "open" | "close" | "none", "stage_transition": true | false, '
        f'"task_complete": true | false{back}}}'
    )


def _object(properties: dict[str, Any]) -> dict[str, Any]:
    return {
        "type": "object",
        "properties": properties,
        "required": list(properties),
        "additionalProperties": False,
    }


def answer_schema(expectation: Expectation, bounds: bool = True) -> dict[str, Any]:
    """The strict JSON schema of one answer (``response_format.json_schema.schema``)."""

    def number(kind: str, low: int, high: int) -> dict[str, Any]:
        return {"type": kind, "minimum": low, "maximum": high} if bounds else {"type": kind}

    def array(items: dict[str, Any], low: int, high: int) -> dict[str, Any]:
        schema: dict[str, Any] = {"type": "array", "items": items}
        if bounds:
            schema.update(minItems=low, maxItems=high)
        return schema

    ids = list(expectation.ids)
    candidate_id = {"type": "integer", "enum": ids}
    view_fields: dict[str, Any] = {
        "view": {"type": "integer", "enum": list(expectation.views)},
        "view_clarity": number("number", 0, 10),
    }
    if expectation.relation == "align":
        axis = {"type": "string", "enum": list(AXES)}
        view_fields["orientation"] = _object({"object_axis": axis, "target_axis": axis})
    elif expectation.relation == "tilt":
        view_fields["orientation"] = _object({"tilt_deg": number("number", *TILT_RANGE)})
    if expectation.prompt == "pivot":
        view_fields["picks"] = array(candidate_id, 1, expectation.max_picks)
    else:
        scores = ("score",) if expectation.prompt == "holistic" else tuple(ANSWER_KEYS.values())
        candidate = _object({"id": candidate_id, **{c: number("integer", 1, 10) for c in scores}})
        view_fields["candidates"] = array(candidate, len(ids), len(ids))
    count = len(expectation.views)
    return _object(
        {
            "views": array(_object(view_fields), count, count),
            "gripper": {"type": "string", "enum": list(GRIPPER)},
            "stage_transition": {"type": "boolean"},
            "task_complete": {"type": "boolean"},
            **(
                {"back_to_stage": number("integer", 0, expectation.earlier_stages)}
                if expectation.earlier_stages
                else {}
            ),
        }
    )


def schema_name(expectation: Expectation) -> str:
    return f"antigrounding_{expectation.prompt}_{expectation.kind}"


# -------------------------------------------------------------------------------------------- render
def marks_text(request: AssessRequest) -> str:
    """Which object each Set-of-Mark number drawn in the views marks, so that a number means something."""
    if not request.task.marks:
        return "No object numbers are drawn."
    lines = "\n".join(f"- {m.number}: {m.label}" for m in request.task.marks)
    return f"The white numbers drawn on objects mark them (number: object):\n{lines}"


def relation_text(request: AssessRequest) -> str:
    """The orientation question of an orientation-sensitive stage and its vocabulary; empty for other stages."""
    stage = request.task.stage
    held, reference = stage.object_label or "the held object", stage.reference_label or "the reference"
    if stage.relation == "align":
        return (
            f"This stage is orientation-sensitive. The arrows drawn on the {held} and on the {reference} are their "
            "own axes (red x, green y, blue z; -x and -y point opposite the red and green arrows). In each view, "
            f"judge which horizontal axis of the {held} must point the same way as which horizontal axis of the "
            f'{reference} for the stage to succeed, and give it as "orientation": '
            '{"object_axis": one of "+x", "-x", "+y", "-y", "target_axis": one of "+x", "-x", "+y", "-y"}. '
            f"The planner turns the {held} to that relation while it moves."
        )
    if stage.relation == "tilt":
        return (
            f"This stage is orientation-sensitive. The arrows drawn on the {held} and on the {reference} are their "
            "own axes (red x, green y, blue z). In each view, judge how far the "
            f"{held}'s z axis must be tilted from upright toward the {reference} for the stage to succeed, and give "
            f'it as "orientation": {{"tilt_deg": <degrees from {TILT_RANGE[0]} to {TILT_RANGE[1]}>}}. The planner '
            f"tilts the {held} to that angle while it moves."
        )
    return ""


def precondition_text(request: AssessRequest, earlier: int) -> str:
    """The question whether an earlier stage's result no longer holds, with those stages; empty when not asked."""
    if not earlier:
        return ""
    lines = "\n".join(
        f"{i + 1}. {name}: {text}" for i, (name, text) in enumerate(request.task.stages[:earlier])
    )
    return (
        f"Earlier stages of this task, done before this one:\n{lines}\nIf the views show that the result of one of "
        "them no longer holds (the object it grasped is not in the gripper, the object it placed is no longer where "
        'it was placed), answer "back_to_stage" with that stage\'s number, the earliest such; otherwise 0.'
    )


def render(template: Template, request: AssessRequest, bounds: bool = True) -> RenderedPrompt:
    ids = tuple(s.id for s in request.segments)
    stage = request.task.stage
    # Asked from the second stage on, of a template that asks it, when the request names the stages.
    earlier = min(stage.index, len(request.task.stages)) if template.precondition else 0
    expectation = Expectation(
        prompt=request.prompt,
        kind=request.kind,
        views=tuple(request.views),
        ids=ids,
        relation=stage.relation,
        earlier_stages=earlier,
    )
    context = {
        "instruction": request.task.instruction,
        "task": request.task.task,
        "stage_number": str(stage.index + 1),
        "stage_count": str(stage.count),
        "stage_name": stage.name,
        "stage_description": stage.description,
        "candidates": "\n".join(f"- {palette.label(i)}: {palette.colour_name(i)}" for i in ids),
        "ids": ", ".join(palette.label(i) for i in ids),
        "count": str(len(ids)),
        "max_picks": str(expectation.max_picks),
        "view": str(request.views[0]),
        "views": ", ".join(f"View {v}" for v in request.views),
        "view_count": str(len(request.views)),
        "format": answer_format(expectation),
        "marks": marks_text(request),
        "relation": relation_text(request),
        "precondition": precondition_text(request, earlier),
        "inset": inset_text(request.insets),
    }
    # A one-view layout (AG-MVECW, the PIVOT-style baseline) is that view with a banner and legend: the single-view
    # wording fits it, "1 views side by side" does not.
    shape = template.view if request.kind == "view" or len(request.views) == 1 else template.assess
    return RenderedPrompt(
        template=template,
        system=template.system.substitute(context, errors=""),
        user=shape.substitute(context, errors=""),
        schema=answer_schema(expectation, bounds),
        expectation=expectation,
        context=context,
    )
