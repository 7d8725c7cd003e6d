"""``[[evaluators]]``: one table per evaluator worker."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from shared.config import ConfigModel


class OracleEvaluatorConfig(ConfigModel):
    """The embedded oracle: scores from privileged twin state, answering in the VLM response schema. Not a VLM."""

    name: str = Field(
        pattern=r"^[a-z0-9][a-z0-9_-]*$", description="key chunk: ag/<cell>/evaluator/<name>/assess"
    )
    provider: Literal["oracle"]
    seed: int = Field(0, description="seed of the perception-noise model")
    noise: float = Field(
        0.0, ge=0, le=5, description="perception noise (score points) of a perfectly clear view"
    )
    latency_s: float = Field(
        0.0, ge=0, le=120, description="injected latency per call, to emulate a slow VLM"
    )
    timeout_s: float = Field(10.0, gt=0, description="fusion's deadline for one call to this evaluator")


EvaluatorConfig = OracleEvaluatorConfig
