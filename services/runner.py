"""The body of every ``python -m services.<name>``: parse flags, load and validate the config, run the service."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

from shared.bus import zenoh_config
from shared.errors import ConfigError
from shared.logging import setup_logging
from shared.service import Service, run_service
from shared.settings.project import ProjectConfig, load_project_config


def service_main(
    service: type[Service],
    argv: list[str] | None,
    default_instance: Callable[[ProjectConfig], str],
    instance_help: str = "instance name in this service's keys",
) -> int:
    parser = argparse.ArgumentParser(
        prog=f"python -m services.{service.name}", description=(service.__doc__ or "").strip()
    )
    parser.add_argument("--config", help="TOML config file (default: $AG_CONFIG, else configs/default.toml)")
    parser.add_argument("--instance", help=instance_help)
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key"
    )
    args = parser.parse_args(argv)
    try:
        config, _ = load_project_config(args.config, args.set)
        instance = args.instance or default_instance(config)
        # The Zenoh side of the config too (ZENOH_CONFIG base file, TLS certificate paths): a bad one stops the
        # service here with its name, not in a traceback or a silent wait for a router it can never reach.
        zenoh_config(config.zenoh)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    setup_logging(config.log_level, prefix=f"{service.name}/{instance}")
    return run_service(service, config.zenoh, config.cell, instance, config=config)
