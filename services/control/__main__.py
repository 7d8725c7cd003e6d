"""`python -m services.control [--config FILE] [--instance NAME] [--set KEY=VALUE]`: the control service and its REST API (one per cell)."""

from services.control.service import ControlService
from services.runner import service_main


def main(argv: list[str] | None = None) -> int:
    return service_main(ControlService, argv, lambda config: config.control.instance)


if __name__ == "__main__":
    raise SystemExit(main())
