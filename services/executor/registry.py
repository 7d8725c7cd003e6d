"""The executor's robot backends by name: the one module that knows them all.

The service asks it for the backend an episode names (``make_backend``); the backends (``backends.py``,
``rtde_backend.py``) implement ``RobotBackend`` and never import it back, so adding a backend is a module and a line
here, and no backend depends on another.
"""

from __future__ import annotations

from collections.abc import Callable

from services.executor.backends import DryRunBackend, RobotBackend, SimWorldBackend
from shared.errors import SafetyError
from shared.settings.executor import ExecutorConfig

BackendFactory = Callable[[ExecutorConfig, str], RobotBackend]


def _sim(config: ExecutorConfig, secret_env: str) -> RobotBackend:
    return SimWorldBackend(config.sim, config.control_hz)


def _dry_run(config: ExecutorConfig, secret_env: str) -> RobotBackend:
    return DryRunBackend(config.control_hz)


def _rtde(config: ExecutorConfig, secret_env: str) -> RobotBackend:
    from services.executor.rtde_backend import RtdeBackend  # loaded only where a robot is configured

    return RtdeBackend(config, secret_env)


BACKENDS: dict[str, BackendFactory] = {"sim": _sim, "dry-run": _dry_run, "rtde": _rtde}


def make_backend(name: str, config: ExecutorConfig, secret_env: str = "AG_TOKEN_SECRET") -> RobotBackend:
    factory = BACKENDS.get(name)
    if factory is None:
        raise SafetyError(f"unknown executor backend {name!r} (known: {', '.join(BACKENDS)})")
    return factory(config, secret_env)
