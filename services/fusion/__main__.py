"""`python -m services.fusion [--config FILE] [--instance NAME] [--set KEY=VALUE]`: a fusion service (stateless, run any number)."""

from services.fusion.service import FusionService
from services.runner import service_main


def main(argv: list[str] | None = None) -> int:
    return service_main(FusionService, argv, lambda config: config.fusion.instance)


if __name__ == "__main__":
    raise SystemExit(main())
