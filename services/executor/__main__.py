"""`python -m services.executor [--config FILE] [--instance NAME] [--set KEY=VALUE]`: the executor (one per robot)."""

from services.executor.service import ExecutorService
from services.runner import service_main


def main(argv: list[str] | None = None) -> int:
    return service_main(ExecutorService, argv, lambda config: config.executor.instance)


if __name__ == "__main__":
    raise SystemExit(main())
