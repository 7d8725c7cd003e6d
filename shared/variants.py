"""The method's variants (paper Table II and the PIVOT baseline), policy variants and the prompt each asks."""

from __future__ import annotations

import re
from typing import Annotated, Literal, get_args

from pydantic import AfterValidator, Field

# The method (full) and its ablations (paper Table II), and the PIVOT-style baseline (docs/architecture.md,
# "Variants").
MethodVariant = Literal["full", "svt", "mvecw", "vgtg", "rcrm", "pivot"]
VARIANTS: tuple[str, ...] = get_args(MethodVariant)
# An external VLA policy configured under ``[[policies]]`` runs as the variant ``policy:<name>`` (paper Table I's
# other rows: pi0, pi0.5, OpenVLA over their authors' servers); its actions pass the same filter, gate and grants.
POLICY_PREFIX = "policy:"
POLICY_NAME = r"[a-z0-9][a-z0-9_-]{0,47}"
_POLICY_VARIANT = re.compile(rf"^{re.escape(POLICY_PREFIX)}{POLICY_NAME}$")


def _check_variant(value: str) -> str:
    if value in VARIANTS or _POLICY_VARIANT.match(value):
        return value
    raise ValueError(
        f"{value!r} is not a variant: one of {', '.join(VARIANTS)}, or policy:<configured policy name>"
    )


def policy_name(variant: str) -> str | None:
    """The policy a ``policy:<name>`` variant runs, or None for the method and its ablations."""
    return variant[len(POLICY_PREFIX) :] if variant.startswith(POLICY_PREFIX) else None


Variant = Annotated[
    str,
    AfterValidator(_check_variant),
    Field(
        json_schema_extra={"pattern": rf"^({'|'.join(VARIANTS)}|{re.escape(POLICY_PREFIX)}{POLICY_NAME})$"},
        description=f"{', '.join(VARIANTS)}, or policy:<name> of a configured [[policies]] entry",
    ),
]
# The prompt an evaluator is asked: four criteria (the method), one holistic score (AG-SVT), ranked picks (PIVOT).
PromptKind = Literal["structured", "holistic", "pivot"]
PROMPT_KINDS: tuple[str, ...] = get_args(PromptKind)


def prompt_for(variant: str) -> PromptKind:
    """The prompt a variant asks its evaluators: AG-SVT the holistic score, the PIVOT baseline its picks."""
    if variant == "svt":
        return "holistic"
    if variant == "pivot":
        return "pivot"
    return "structured"
