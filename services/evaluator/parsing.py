"""From a model's text to validated ``ViewAssessment``s: extract, repair, validate types and meaning.

The chain (``docs/vlm-apis.md``): strip code fences and prose, ``json.loads``, else ``raw_decode`` from the first
``{``, else a repair pass (trailing commas, single quotes, Python literals, comments, bare keys and words, raw
newlines in strings) and, for an answer cut off mid-object, closing what is open at the last complete value. Then
every asked view is checked on its own: every drawn id present exactly once and no other, every criterion a number
in 1-10, view clarity in 0-10, picks among the drawn ids, and, for an orientation-sensitive stage, the view's
orientation relation in its vocabulary (two axes among +x, -x, +y, -y, or a tilt of 0-180 degrees); the global
signals (gripper enum, two booleans) are checked once. A view whose relation is missing or outside the vocabulary is
an invalid view, like one with a bad score. Numbers written as strings ("7", "7/10"), ids written as labels ("T3") and a few spellings are
accepted; values out of range are errors, never clipped. Nothing here raises on model output: every problem
becomes an error message written to be sent back to the model in the one re-ask.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from typing import Any

from services.evaluator.prompts import ANSWER_KEYS, GRIPPER, TILT_RANGE, Expectation
from shared import palette
from shared.messages import AXES, CRITERIA, CandidateScores, OrientationRelation, Signals, ViewAssessment

_FENCE = re.compile(r"```[ \t]*(?:json|JSON|json5|javascript)?[ \t]*\r?\n?(.*?)(?:```|$)", re.S)
_NUMBER = re.compile(r"^\s*([-+]?\d+(?:\.\d+)?)\s*(?:/\s*10(?:\.0+)?)?\s*$")
_ID = re.compile(r"^\s*(?:T|t|id|ID|#)?\s*(\d+)\s*$")
_STAGE = re.compile(r"^\s*(?:stage\s*)?(\d+)\s*$", re.IGNORECASE)
_VIEW = re.compile(r"^\s*(?:view|View|VIEW|v|V)?\s*[_ #-]?\s*(\d+)\s*$")
_REFUSAL = re.compile(
    r"\b(I'?m sorry|I am sorry|I apologi[sz]e|I can(?:no|')t (?:help|assist|comply|provide|do)|"
    r"I (?:am|'m) (?:unable|not able) to|I won'?t be able)",
    re.I,
)
_ALIASES = {
    "safety": ("safety", "safe"),
    "task_alignment": ("task_alignment", "alignment", "task alignment", "taskalignment"),
    "efficiency": ("efficiency", "efficient"),
    "physical_plausibility": (
        "physical_plausibility",
        "plausibility",
        "physical plausibility",
        "physicalplausibility",
    ),
}
_CLARITY_KEYS = ("view_clarity", "clarity", "q", "q_view", "view_usefulness", "usefulness")
_RELATION_KEYS = ("orientation", "relation", "orientation_relation")
_TILT_KEYS = ("tilt_deg", "tilt", "angle_deg", "angle", "tilt_degrees")
_AXIS = re.compile(r"^\s*([+\-\u2212]?)\s*([xy])\s*(?:[-_ ]?axis)?\s*$", re.I)
_DEGREES = re.compile(r"\s*(?:°|deg(?:rees?)?)\s*$", re.I)
_CANDIDATE_KEYS = ("candidates", "scores", "trajectories")
_SCORE_KEYS = ("score", "overall", "holistic", "holistic_score")
_GRIPPER_WORDS = {
    "open": "open",
    "opened": "open",
    "release": "open",
    "close": "close",
    "closed": "close",
    "grasp": "close",
    "none": "none",
    "no": "none",
    "null": "none",
    "": "none",
    "no_action": "none",
    "keep": "none",
}


class AnswerError(Exception):
    """The text holds no usable JSON object; the message is written for the model."""


@dataclass
class Parsed:
    """One answer, checked: usable views, the errors of the others, the global signals (None when unusable)."""

    views: dict[int, ViewAssessment] = field(default_factory=dict)
    view_errors: dict[int, list[str]] = field(default_factory=dict)
    signals: Signals | None = None
    global_errors: list[str] = field(default_factory=list)
    repaired: bool = False

    @property
    def errors(self) -> list[str]:
        out = list(self.global_errors)
        for errors in self.view_errors.values():
            out.extend(errors)
        return out

    @property
    def ok(self) -> bool:
        return not self.view_errors and not self.global_errors and self.signals is not None


# ----------------------------------------------------------------------------------------- extraction
def detect_refusal(text: str) -> str | None:
    """A refusal written as prose (no JSON object at all); servers with a ``refusal`` field say so directly."""
    if "{" in text:
        return None
    match = _REFUSAL.search(text)
    return text.strip()[:300] if match else None


def _decode_at_start(text: str) -> dict[str, Any] | None:
    try:
        value, _ = json.JSONDecoder().raw_decode(text)
    except json.JSONDecodeError:
        return None
    return value if isinstance(value, dict) else None


def _longest_object(text: str) -> dict[str, Any] | None:
    """The longest object that decodes from any ``{`` after the first (prose before the answer held braces).

    Longest, because every inner object of the answer (one candidate's scores) decodes too."""
    best: tuple[int, dict[str, Any]] | None = None
    decoder = json.JSONDecoder()
    start = text.find("{", text.find("{") + 1)
    tries = 0
    while start >= 0 and tries < 50:
        tries += 1
        fixed = repair(text[start:])
        try:
            value, end = decoder.raw_decode(fixed)
        except json.JSONDecodeError:
            value, end = None, 0
        if isinstance(value, dict) and (best is None or end > best[0]):
            best = (end, value)
        start = text.find("{", start + 1)
    return best[1] if best else None


def repair(text: str) -> str:
    """Make near-JSON JSON: quotes, literals, comments, bare keys and words, trailing commas (outside strings)."""
    text = text.replace("\u201c", '"').replace("\u201d", '"')
    out: list[str] = []
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if c in "\"'":
            quote, j, chars = c, i + 1, []
            while j < n and text[j] != quote:
                if text[j] == "\\" and j + 1 < n:
                    pair = text[j : j + 2]
                    chars.append("'" if pair == "\\'" else pair)
                    j += 2
                    continue
                ch = text[j]
                if ch == '"':  # only possible inside a single-quoted string
                    chars.append('\\"')
                elif ch == "\n":
                    chars.append("\\n")
                elif ch == "\t":
                    chars.append("\\t")
                elif ch == "\r":
                    chars.append("\\r")
                else:
                    chars.append(ch)
                j += 1
            out.append('"' + "".join(chars) + ('"' if j < n else ""))
            i = j + 1
            continue
        if text.startswith("//", i):
            end = text.find("\n", i)
            i = n if end < 0 else end
            continue
        if text.startswith("/*", i):
            end = text.find("*/", i + 2)
            i = n if end < 0 else end + 2
            continue
        if (c.isalpha() or c == "_") and not (c in "eE" and out and out[-1][-1:].isdigit()):
            j = i
            while j < n and (text[j].isalnum() or text[j] in "_-"):
                j += 1
            word = text[i:j]
            rest = text[j:].lstrip()
            if rest.startswith(":"):
                out.append(json.dumps(word))
            elif word in ("True", "true"):
                out.append("true")
            elif word in ("False", "false"):
                out.append("false")
            elif word in ("None", "null", "NaN", "undefined"):
                out.append("null")
            else:
                out.append(json.dumps(word))
            i = j
            continue
        if c in "}]":
            while out and out[-1].isspace():
                out.pop()
            if out and out[-1] == ",":
                out.pop()
        out.append(c)
        i += 1
    return "".join(out)


def _close_truncated(text: str) -> Any | None:
    """An object cut off mid-way: keep everything up to the last complete value and close what is open."""
    stack: list[str] = []
    cuts: list[tuple[int, str]] = []
    in_string = escaped = False
    for k, c in enumerate(text):
        if in_string:
            if escaped:
                escaped = False
            elif c == "\\":
                escaped = True
            elif c == '"':
                in_string = False
            continue
        if c == '"':
            in_string = True
        elif c in "{[":
            stack.append("}" if c == "{" else "]")
        elif c in "}]":
            if not stack:
                break
            stack.pop()
            if stack:
                cuts.append((k + 1, "".join(reversed(stack))))
        elif c == "," and stack:
            cuts.append((k, "".join(reversed(stack))))
    for end, closers in reversed(cuts[-400:]):
        try:
            return json.loads(text[:end] + closers)
        except json.JSONDecodeError:
            continue
    return None


def extract_object(text: str) -> tuple[dict[str, Any], bool]:
    """The answer's JSON object and whether it needed repair; ``AnswerError`` when there is none."""
    stripped = text.strip().lstrip("\ufeff")
    if not stripped:
        raise AnswerError("the answer was empty: reply with the JSON object")
    pieces = [m.group(1) for m in _FENCE.finditer(stripped) if "{" in m.group(1)] + [stripped]
    for piece in pieces:
        try:
            value = json.loads(piece)
        except json.JSONDecodeError:
            continue
        if isinstance(value, dict | list):
            return _as_object(value), piece is not stripped
    for piece in pieces:
        start = piece.find("{")
        if start < 0:
            continue
        fixed = repair(piece[start:])
        value = _decode_at_start(piece[start:]) or _decode_at_start(fixed) or _close_truncated(fixed)
        if isinstance(value, dict):
            return value, True
    for piece in pieces:
        value = _longest_object(piece)
        if value is not None:
            return value, True
    if "{" not in stripped:
        raise AnswerError("the answer holds no JSON object: reply with the JSON object only")
    raise AnswerError(
        "the JSON object in the answer does not parse (cut off or malformed): reply with valid JSON"
    )


def _as_object(value: dict[str, Any] | list[Any]) -> dict[str, Any]:
    return value if isinstance(value, dict) else {"views": value}


# ----------------------------------------------------------------------------------------- coercion
def _number(value: Any) -> float | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, int | float):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, str):
        match = _NUMBER.match(value)
        if match:
            return float(match.group(1))
    return None


def _integer_like(value: Any, pattern: re.Pattern[str]) -> int | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, str):
        match = pattern.match(value)
        if match:
            return int(match.group(1))
    return None


def _boolean(value: Any) -> bool | None:
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    if isinstance(value, str):
        word = value.strip().lower()
        if word in ("true", "yes", "1"):
            return True
        if word in ("false", "no", "0"):
            return False
    return None


def _lookup(entry: dict[str, Any], names: tuple[str, ...]) -> tuple[bool, Any]:
    normalised = {str(k).strip().lower().replace("-", "_"): v for k, v in entry.items()}
    for name in names:
        key = name.lower().replace("-", "_")
        if key in normalised:
            return True, normalised[key]
        key = key.replace(" ", "_")
        if key in normalised:
            return True, normalised[key]
    return False, None


def _keyed_list(value: Any, key: str, pattern: re.Pattern[str]) -> Any:
    """``{"T1": {...}, "T2": {...}}`` -> ``[{"id": 1, ...}, ...]`` (a map keyed by id instead of a list)."""
    if not isinstance(value, dict) or not value:
        return value
    if not all(_integer_like(k, pattern) is not None for k in value):
        return value
    items = []
    for k, v in value.items():
        if isinstance(v, dict):
            items.append({key: _integer_like(k, pattern), **v})
        else:
            items.append({key: _integer_like(k, pattern), "score": v})
    return items


# ----------------------------------------------------------------------------------------- validation
def _check_view(
    entry: dict[str, Any], view: int, expect: Expectation
) -> tuple[ViewAssessment | None, list[str]]:
    where = f"view {view}"
    errors: list[str] = []
    found, raw_clarity = _lookup(entry, _CLARITY_KEYS)
    clarity = _number(raw_clarity)
    if not found:
        errors.append(f"{where}: view_clarity is missing")
    elif clarity is None:
        errors.append(f"{where}: view_clarity must be a number from 0 to 10, got {raw_clarity!r}")
    elif not 0 <= clarity <= 10:
        errors.append(f"{where}: view_clarity is {raw_clarity}, expected 0 to 10")
    relation = None
    if expect.relation is not None:
        relation, relation_errors = _check_relation(entry, where, expect.relation)
        errors += relation_errors
    if expect.prompt == "pivot":
        picks, pick_errors = _check_picks(entry, where, expect)
        errors += pick_errors
        if errors:
            return None, errors
        return ViewAssessment(
            view=view, valid=True, clarity=float(clarity), picks=picks, relation=relation
        ), []
    scores, score_errors = _check_candidates(entry, where, expect)
    errors += score_errors
    if errors:
        return None, errors
    return ViewAssessment(view=view, valid=True, clarity=float(clarity), scores=scores, relation=relation), []


def _axis(value: Any) -> str | None:
    """``"+x"``, ``"x"``, ``"-Y"``, ``"x axis"``, a Unicode minus: one of ``AXES``; None otherwise."""
    if not isinstance(value, str):
        return None
    match = _AXIS.match(value)
    if not match:
        return None
    sign = "-" if match.group(1) in ("-", "\u2212") else "+"
    axis = f"{sign}{match.group(2).lower()}"
    return axis if axis in AXES else None


def _check_relation(
    entry: dict[str, Any], where: str, kind: str
) -> tuple[OrientationRelation | None, list[str]]:
    found, raw = _lookup(entry, _RELATION_KEYS)
    listed = ", ".join(f'"{a}"' for a in AXES)
    if not found:
        return None, [f"{where}: orientation is missing (this stage asks for its orientation relation)"]
    if not isinstance(raw, dict):
        return None, [f"{where}: orientation must be an object, got {raw!r}"]
    if kind == "align":
        axes: dict[str, str] = {}
        errors: list[str] = []
        for name in ("object_axis", "target_axis"):
            present, value = _lookup(raw, (name, name.replace("_axis", "")))
            axis = _axis(value) if present else None
            if not present:
                errors.append(f"{where}: orientation.{name} is missing (one of {listed})")
            elif axis is None:
                errors.append(f"{where}: orientation.{name} must be one of {listed}, got {value!r}")
            else:
                axes[name] = axis
        if errors:
            return None, errors
        return OrientationRelation(kind="align", **axes), []  # type: ignore[arg-type]
    present, value = _lookup(raw, _TILT_KEYS)
    degrees = _number(_DEGREES.sub("", value) if isinstance(value, str) else value)
    low, high = TILT_RANGE
    if not present:
        return None, [f"{where}: orientation.tilt_deg is missing (degrees from {low} to {high})"]
    if degrees is None:
        return None, [f"{where}: orientation.tilt_deg must be a number of degrees, got {value!r}"]
    if not low <= degrees <= high:
        return None, [f"{where}: orientation.tilt_deg is {value}, expected {low} to {high}"]
    return OrientationRelation(kind="tilt", tilt_deg=degrees), []


def _check_picks(entry: dict[str, Any], where: str, expect: Expectation) -> tuple[list[int], list[str]]:
    found, raw = _lookup(entry, ("picks", "best", "best_ids", "selected"))
    if not found:
        return [], [f"{where}: picks is missing"]
    if isinstance(raw, int | str) and not isinstance(raw, bool):
        raw = [raw]
    if not isinstance(raw, list) or not raw:
        return [], [f"{where}: picks must be a non-empty list of candidate ids, got {raw!r}"]
    picks: list[int] = []
    errors: list[str] = []
    for item in raw:
        cid = _integer_like(item, _ID)
        if cid is None or cid not in expect.ids:
            errors.append(f"{where}: pick {item!r} is not one of the candidates {_labels(expect.ids)}")
        elif cid in picks:
            errors.append(f"{where}: {palette.label(cid)} is picked twice")
        else:
            picks.append(cid)
    if len(raw) > expect.max_picks:
        errors.append(f"{where}: {len(raw)} picks, at most {expect.max_picks} allowed")
    return picks, errors


def _check_candidates(
    entry: dict[str, Any], where: str, expect: Expectation
) -> tuple[list[CandidateScores], list[str]]:
    found, raw = _lookup(entry, _CANDIDATE_KEYS)
    raw = _keyed_list(raw, "id", _ID)
    if not found:
        return [], [f"{where}: candidates is missing"]
    if not isinstance(raw, list):
        return [], [f"{where}: candidates must be a list of objects with an id, got {type(raw).__name__}"]
    errors: list[str] = []
    by_id: dict[int, CandidateScores] = {}
    named: set[int] = set()  # ids that have an entry, usable or not
    for item in raw:
        if not isinstance(item, dict):
            errors.append(f"{where}: a candidate entry is {item!r}, expected an object with an id")
            continue
        found_id, raw_id = _lookup(item, ("id", "candidate", "trajectory"))
        cid = _integer_like(raw_id, _ID) if found_id else None
        if cid is None:
            errors.append(f"{where}: a candidate entry has no usable id ({raw_id!r})")
            continue
        label = palette.label(cid)
        if cid not in expect.ids:
            errors.append(f"{where}: {label} is not a drawn candidate (drawn: {_labels(expect.ids)})")
            continue
        if cid in named:
            errors.append(f"{where}: {label} appears twice")
            continue
        named.add(cid)
        values, item_errors = _criteria(item, f"{where}: {label}", expect)
        errors += item_errors
        if not item_errors:
            by_id[cid] = CandidateScores(id=cid, **values)
    missing = [i for i in expect.ids if i not in named]
    if missing:
        errors.append(f"{where}: no scores for {_labels(tuple(missing))}")
    if errors:
        return [], errors
    return [by_id[i] for i in expect.ids], []


def _criteria(item: dict[str, Any], where: str, expect: Expectation) -> tuple[dict[str, float], list[str]]:
    errors: list[str] = []
    if expect.prompt == "holistic":
        found, raw = _lookup(item, _SCORE_KEYS)
        value = _number(raw)
        if not found:
            return {}, [f"{where}: score is missing"]
        if value is None:
            return {}, [f"{where}: score must be a number from 1 to 10, got {raw!r}"]
        if not 1 <= value <= 10:
            return {}, [f"{where}: score is {raw}, expected 1 to 10"]
        return dict.fromkeys(CRITERIA, value), []
    values: dict[str, float] = {}
    for field_name, criterion in ANSWER_KEYS.items():
        found, raw = _lookup(item, _ALIASES[criterion])
        value = _number(raw)
        if not found:
            errors.append(f"{where}: {criterion} is missing")
        elif value is None:
            errors.append(f"{where}: {criterion} must be a number from 1 to 10, got {raw!r}")
        elif not 1 <= value <= 10:
            errors.append(f"{where}: {criterion} is {raw}, expected 1 to 10")
        else:
            values[field_name] = value
    return values, errors


def _labels(ids: tuple[int, ...]) -> str:
    return ", ".join(palette.label(i) for i in ids)


def _signals(data: dict[str, Any], earlier_stages: int = 0) -> tuple[Signals | None, list[str]]:
    errors: list[str] = []
    found, raw = _lookup(data, ("gripper", "gripper_action", "gripper_command"))
    gripper = None
    if not found:
        errors.append('gripper is missing (one of "open", "close", "none")')
    else:
        word = "none" if raw is None else raw.strip().lower() if isinstance(raw, str) else None
        gripper = _GRIPPER_WORDS.get(word) if word is not None else None
        if gripper is None:
            errors.append(f'gripper must be one of "open", "close", "none", got {raw!r}')
    flags: dict[str, bool] = {}
    for name in ("stage_transition", "task_complete"):
        found, raw = _lookup(data, (name,))
        value = _boolean(raw)
        if not found:
            errors.append(f"{name} is missing (true or false)")
        elif value is None:
            errors.append(f"{name} must be true or false, got {raw!r}")
        else:
            flags[name] = value
    regress: int | None = None
    if earlier_stages:
        # Missing reads as 0 (nothing undone): a model that leaves it out has not seen a stage come undone.
        found, raw = _lookup(data, ("back_to_stage",))
        back = _integer_like(raw, _STAGE) if found and raw is not None else 0
        if back is None or not 0 <= back <= earlier_stages:
            errors.append(
                f"back_to_stage must be 0 or an earlier stage's number 1-{earlier_stages}, got {raw!r}"
            )
        elif back:
            regress = back - 1
    if errors or gripper not in GRIPPER:  # the loop above names an unknown gripper command
        return None, errors
    return Signals(gripper=gripper, regress_to=regress, **flags), []  # type: ignore[arg-type]


def _view_entries(data: dict[str, Any], expect: Expectation) -> tuple[list[Any] | None, list[str]]:
    found, raw = _lookup(data, ("views", "view_assessments", "assessments"))
    if not found:
        single = any(_lookup(data, keys)[0] for keys in (_CANDIDATE_KEYS, ("picks",), _CLARITY_KEYS))
        if single and len(expect.views) == 1:
            return [data], []  # a single-view answer without the wrapper
        return None, ["views is missing: give one entry per view"]
    raw = _keyed_list(raw, "view", _VIEW)
    if isinstance(raw, dict) and len(expect.views) == 1:
        raw = [raw]
    if not isinstance(raw, list):
        return None, [f"views must be a list with one entry per view, got {type(raw).__name__}"]
    return raw, []


def validate(data: dict[str, Any], expect: Expectation) -> Parsed:
    """Check an extracted object against what was asked; every problem becomes an error for the re-ask."""
    parsed = Parsed()
    parsed.signals, parsed.global_errors = _signals(data, expect.earlier_stages)
    entries, errors = _view_entries(data, expect)
    if entries is None:
        parsed.global_errors += errors
        for view in expect.views:
            parsed.view_errors[view] = [f"view {view}: no entry"]
        return parsed
    seen: dict[int, dict[str, Any]] = {}
    for position, entry in enumerate(entries):
        if not isinstance(entry, dict):
            parsed.global_errors.append(f"views[{position}] is {entry!r}, expected an object")
            continue
        found, raw_view = _lookup(entry, ("view", "view_id"))
        view = _integer_like(raw_view, _VIEW) if found else None
        if view is None and len(expect.views) == 1 and len(entries) == 1:
            view = expect.views[0]  # the only view asked, unnamed
        if view is None:
            parsed.global_errors.append(f"views[{position}] has no usable view number ({raw_view!r})")
        elif view not in expect.views:
            parsed.global_errors.append(
                f"view {view} was not asked for (asked: {', '.join(str(v) for v in expect.views)})"
            )
        elif view in seen:
            parsed.view_errors.setdefault(view, []).append(f"view {view}: appears twice")
        else:
            seen[view] = entry
    for view in expect.views:
        if view in parsed.view_errors:
            continue
        if view not in seen:
            parsed.view_errors[view] = [f"view {view}: no entry"]
            continue
        assessment, view_errors = _check_view(seen[view], view, expect)
        if assessment is None:
            parsed.view_errors[view] = view_errors
        else:
            parsed.views[view] = assessment
    return parsed


def parse_answer(text: str, expect: Expectation) -> Parsed:
    """The whole chain for one answer text. Never raises on model output."""
    try:
        data, repaired = extract_object(text)
    except AnswerError as exc:
        parsed = Parsed(global_errors=[str(exc)])
        for view in expect.views:
            parsed.view_errors[view] = [f"view {view}: no entry"]
        return parsed
    parsed = validate(data, expect)
    parsed.repaired = repaired
    return parsed
