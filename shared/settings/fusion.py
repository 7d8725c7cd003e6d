"""``[fusion]``: view selection and fusion settings."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator, model_validator

from shared.config import ConfigModel
from shared.messages import PAPER_WEIGHTS, check_weights


class FusionConfig(ConfigModel):
    instance: str = Field("main", description="instance name in the fusion keys")
    weights: tuple[float, float, float, float] = Field(
        PAPER_WEIGHTS,
        description="criterion weights: safety, task alignment, efficiency, physical plausibility",
    )
    lambda_c: float = Field(0.5, ge=0, description="disagreement penalty of Eq. 2 (σ_v of Eq. 7)")
    active_views: int = Field(3, ge=1, le=8, description="views kept active and fused per step")
    initial_views: list[int] = Field(
        default_factory=lambda: [1, 4, 7], description="active views of an episode's first step"
    )
    canonical_view: int = Field(
        1, ge=1, description="the single view of ablation AG-MVECW and the PIVOT-style baseline"
    )
    unused_views: Literal["eager", "lazy"] = Field(
        "eager",
        description="eager: rank every unused view at once (lowest latency); lazy: only as replacement needs",
    )
    render: bool = Field(
        True,
        description="render the views; false only for oracle studies (a VLM evaluator refuses requests without images)",
    )
    speculate: bool = Field(
        True,
        description="ask the incumbent active views' assessment in the ranking round; when Eq. 1's replacement keeps "
        "them it is the protocol's own answer (one VLM round), else it is asked again (a round and calls more)",
    )
    speculate_sets: int = Field(
        1,
        ge=1,
        le=16,
        description="active-view sets whose assessment is asked speculatively (with speculate; more than 1 only "
        "with eager unused_views): 1 the incumbent; K > 1 also the K - 1 sets one swap away most likely by the previous step's view ranks "
        "(services/fusion/speculation.py). Each set costs one call per evaluator; the unused ones are spent",
    )
    quorum: int = Field(1, ge=1, description="evaluators with valid answers needed for a decision")
    render_retries: int = Field(2, ge=0, description="re-tries of a failed render on another worker")
    # Two VLM rounds per step (ranking, then assessment; more with the lazy policy) at ~10-30 s per real VLM call.
    timeout_s: float = Field(180.0, gt=0, description="deadline of one decision (control side)")

    @field_validator("weights")
    @classmethod
    def _weights(cls, value: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        check_weights(value)
        return value

    @model_validator(mode="after")
    def _speculation(self) -> FusionConfig:
        # The lazy policy renders only the active views before ranking: a set with an unused view has no image yet.
        if self.speculate_sets > 1 and self.unused_views == "lazy":
            raise ValueError(
                f"speculate_sets = {self.speculate_sets} needs unused_views = 'eager' (lazy renders only the "
                "active views before ranking); use speculate_sets = 1 with lazy"
            )
        return self
