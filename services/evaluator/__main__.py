"""`python -m services.evaluator [--config FILE] [--instance NAME] [--set KEY=VALUE]`: one evaluator worker; NAME is the evaluator."""

from services.evaluator.service import EvaluatorService
from services.runner import service_main
from shared.errors import ConfigError
from shared.settings.project import ProjectConfig


def _only_evaluator(config: ProjectConfig) -> str:
    if len(config.evaluators) != 1:
        names = [e.name for e in config.evaluators]
        raise ConfigError(f"several evaluators are configured ({names}): pick one with --instance NAME")
    return config.evaluators[0].name


def main(argv: list[str] | None = None) -> int:
    return service_main(
        EvaluatorService, argv, _only_evaluator, "the configured evaluator this worker serves"
    )


if __name__ == "__main__":
    raise SystemExit(main())
