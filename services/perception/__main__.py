"""`python -m services.perception [--config FILE] [--instance NAME] [--set KEY=VALUE]`: one perception source."""

from services.perception.service import PerceptionService
from services.runner import service_main
from shared.errors import ConfigError
from shared.settings.project import ProjectConfig


def _first_source(config: ProjectConfig) -> str:
    if not config.perception:
        raise ConfigError("no [[perception]] source is configured: add one, or do not start this service")
    return config.perception[0].name


def main(argv: list[str] | None = None) -> int:
    return service_main(
        PerceptionService,
        argv,
        _first_source,
        instance_help="the [[perception]] entry's name (default: the first)",
    )


if __name__ == "__main__":
    raise SystemExit(main())
