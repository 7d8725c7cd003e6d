"""`python -m services.render [--config FILE] [--instance NAME] [--set KEY=VALUE]`: one render worker; run several for a farm."""

import os
import re
import socket

from services.render.service import RenderService
from services.runner import service_main


def _unique_instance() -> str:
    # Replicas (compose, several hosts) must not share keys: host name and pid tell them apart.
    host = re.sub(r"[^a-z0-9_-]", "-", socket.gethostname().lower())[:24] or "host"
    return f"{host}-{os.getpid()}"


def main(argv: list[str] | None = None) -> int:
    return service_main(RenderService, argv, lambda config: _unique_instance())


if __name__ == "__main__":
    raise SystemExit(main())
