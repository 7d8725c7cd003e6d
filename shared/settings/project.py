"""The whole config file as one validated object: every service loads it, so a bad file stops them all.

Each table's model is its own module of ``shared/settings/`` (``twin``, ``render``, ...); this module composes them.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator

from shared import config as config_io
from shared.config import ConfigModel, ZenohSettings, unique_names
from shared.errors import ConfigError
from shared.settings.control import ControlConfig, PlannerConfig, PolicyConfig
from shared.settings.evaluator import EvaluatorConfig
from shared.settings.executor import ExecutorConfig
from shared.settings.fusion import FusionConfig
from shared.settings.perception import PerceptionConfig
from shared.settings.render import RenderConfig
from shared.settings.twin import TwinConfig
from shared.tokens import SecuritySettings


class ProjectConfig(ConfigModel):
    cell: str = Field("c0", pattern=r"^[a-z0-9][a-z0-9_-]*$", description="the work cell: ag/<cell>/... keys")
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    security: SecuritySettings = Field(default_factory=SecuritySettings)
    twin: TwinConfig = Field(default_factory=TwinConfig)
    render: RenderConfig = Field(default_factory=RenderConfig)
    evaluators: list[EvaluatorConfig] = Field(min_length=1)
    fusion: FusionConfig = Field(default_factory=FusionConfig)
    executor: ExecutorConfig = Field(default_factory=ExecutorConfig)
    control: ControlConfig = Field(default_factory=ControlConfig)
    planner: PlannerConfig = Field(default_factory=PlannerConfig)
    # External VLA policy servers, each an episode variant policy:<name> (none configured: nothing changes).
    policies: list[PolicyConfig] = Field(default_factory=list)
    perception: list[PerceptionConfig] = Field(
        default_factory=list, description="perception sources, one service each (services/perception)"
    )

    @field_validator("evaluators")
    @classmethod
    def _unique_evaluators(cls, value: list[EvaluatorConfig]) -> list[EvaluatorConfig]:
        return unique_names(value, "evaluator")

    @field_validator("policies")
    @classmethod
    def _unique_policies(cls, value: list[PolicyConfig]) -> list[PolicyConfig]:
        return unique_names(value, "policy")

    @model_validator(mode="after")
    def _quorum(self) -> ProjectConfig:
        if self.fusion.quorum > len(self.evaluators):
            raise ValueError(
                f"fusion.quorum {self.fusion.quorum} exceeds the {len(self.evaluators)} configured evaluators"
            )
        return self

    @field_validator("perception")
    @classmethod
    def _unique_sources(cls, value: list[PerceptionConfig]) -> list[PerceptionConfig]:
        return unique_names(value, "perception source")

    @property
    def resync_enabled(self) -> bool:
        """``[twin] resync``, by default on exactly when a perception source is configured."""
        return self.twin.resync if self.twin.resync is not None else bool(self.perception)

    def evaluator(self, name: str) -> EvaluatorConfig:
        for spec in self.evaluators:
            if spec.name == name:
                return spec
        raise ConfigError(
            f"no evaluator named {name!r} in the config (configured: {[e.name for e in self.evaluators]})"
        )

    def policy(self, name: str) -> PolicyConfig:
        for spec in self.policies:
            if spec.name == name:
                return spec
        raise ConfigError(
            f"no policy named {name!r} in the config (configured: {[p.name for p in self.policies]})"
        )


def load_project_config(
    explicit: str | os.PathLike[str] | None = None, overrides: list[str] | None = None
) -> tuple[ProjectConfig, Path]:
    """Load and validate the config file (``--config``, ``$AG_CONFIG`` or the default) with ``--set`` overrides."""
    return config_io.load(ProjectConfig, explicit, overrides)
