"""The completion check's prompt (``configs/prompts/completion-<v>.toml``), its answer form, schema and parsing.

A ``confirm`` question (``AssessRequest.kind``) shows the active views of the state the robot reached, with no
candidates, and asks one thing: is the task complete, and if not, which stage is the first whose result the views
show undone. The answer is three fields, all required (strict structured output):

    {"task_complete": true | false, "unfinished_stage": <0 .. stage count>, "reason": "<a few words>"}

Stages are numbered from 1 in the prompt, as in the assessment templates' ``$stage_number``; 0 means none is
unfinished. A complete answer's stage is ignored; an incomplete one's must name a stage (1 .. count), which becomes
``Completion.unfinished_stage`` counted from 0.

Placeholders: ``$instruction``, ``$task``, ``$stages`` (one ``<number>. <name>: <description>`` line per stage),
``$stage_count``, ``$views``, ``$view_count``, ``$marks``, ``$format``, ``$errors`` (``reask`` only).
"""

from __future__ import annotations

import string
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.evaluator.parsing import AnswerError, extract_object
from services.evaluator.prompts import check_placeholders, marks_text, read_template_file, reask_text
from shared.errors import ConfigError
from shared.messages import AssessRequest, Completion

PROMPT = "completion"
REQUIRED_KEYS = ("version", "prompt", "system", "confirm", "reask")
PLACEHOLDERS = {
    "instruction",
    "task",
    "stages",
    "stage_count",
    "views",
    "view_count",
    "marks",
    "format",
    "errors",
}


@dataclass(frozen=True)
class CompletionTemplate:
    version: str
    system: string.Template
    confirm: string.Template
    reask: string.Template
    path: Path


@dataclass(frozen=True)
class CompletionPrompt:
    template: CompletionTemplate
    system: str
    user: str
    schema: dict[str, Any]
    stage_count: int
    context: dict[str, str]

    def reask(self, errors: list[str]) -> str:
        return reask_text(self.template.reask, self.context, errors)


def load_completion_template(directory: Path, version: str) -> CompletionTemplate:
    """Read and check ``<directory>/<version>.toml``; errors name the file and the key."""
    path, data = read_template_file(directory, version, PROMPT, REQUIRED_KEYS)
    parts = {key: string.Template(data[key].strip()) for key in ("system", "confirm", "reask")}
    for key, template in parts.items():
        check_placeholders(template, path, key, PLACEHOLDERS)
    for key in ("confirm", "reask"):
        if "$format" not in data[key]:
            raise ConfigError(f"{path}: {key}: must contain $format (servers without a schema need the form)")
    if "$errors" not in data["reask"]:
        raise ConfigError(f"{path}: reask: must contain $errors")
    return CompletionTemplate(version=version, path=path, **parts)


def answer_format(stage_count: int) -> str:
    return (
        '{"task_complete": true | false, '
        f'"unfinished_stage": <0 when complete, else 1 to {stage_count}>, "reason": "<a few words>"}}'
    )


def answer_schema(stage_count: int, bounds: bool = True) -> dict[str, Any]:
    stage: dict[str, Any] = {"type": "integer"}
    if bounds:
        stage.update(minimum=0, maximum=stage_count)
    return {
        "type": "object",
        "properties": {
            "task_complete": {"type": "boolean"},
            "unfinished_stage": stage,
            "reason": {"type": "string"},
        },
        "required": ["task_complete", "unfinished_stage", "reason"],
        "additionalProperties": False,
    }


def render_completion(
    template: CompletionTemplate, request: AssessRequest, bounds: bool = True
) -> CompletionPrompt:
    stages = request.task.stages
    context = {
        "instruction": request.task.instruction,
        "task": request.task.task,
        "stages": "\n".join(
            f"{i + 1}. {name}: {description}" for i, (name, description) in enumerate(stages)
        ),
        "stage_count": str(len(stages)),
        "views": ", ".join(f"View {v}" for v in request.views),
        "view_count": str(len(request.views)),
        "marks": marks_text(request),
        "format": answer_format(len(stages)),
    }
    return CompletionPrompt(
        template=template,
        system=template.system.substitute(context, errors=""),
        user=template.confirm.substitute(context, errors=""),
        schema=answer_schema(len(stages), bounds),
        stage_count=len(stages),
        context=context,
    )


def parse_completion(text: str, stage_count: int) -> tuple[Completion | None, list[str]]:
    """The answer as a ``Completion``, or None with what was wrong (the re-ask carries it)."""
    try:
        data, _ = extract_object(text)
    except AnswerError as exc:
        return None, [str(exc)]
    errors = []
    complete = data.get("task_complete")
    if isinstance(complete, str) and complete.strip().lower() in ("true", "false"):
        complete = complete.strip().lower() == "true"
    if not isinstance(complete, bool):
        errors.append(f"task_complete: expected true or false, got {complete!r}")
    stage = data.get("unfinished_stage", 0)
    if isinstance(stage, float) and stage.is_integer():
        stage = int(stage)
    if isinstance(stage, bool) or not isinstance(stage, int) or not 0 <= stage <= stage_count:
        errors.append(f"unfinished_stage: expected an integer from 0 to {stage_count}, got {stage!r}")
    elif complete is False and stage == 0:
        errors.append(
            f"unfinished_stage: the task is not complete, so name its first unfinished stage (1 to {stage_count})"
        )
    reason = data.get("reason", "")
    if errors:
        return None, errors
    return Completion(
        complete=bool(complete),
        unfinished_stage=None if complete else int(stage) - 1,
        reason=str(reason)[:1000],
    ), []
