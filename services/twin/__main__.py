"""`python -m services.twin [--config FILE] [--instance NAME] [--set KEY=VALUE]`: the digital twin (one per cell)."""

from services.runner import service_main
from services.twin.service import TwinService


def main(argv: list[str] | None = None) -> int:
    return service_main(TwinService, argv, lambda config: config.twin.instance)


if __name__ == "__main__":
    raise SystemExit(main())
