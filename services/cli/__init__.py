"""The tools layer: the ``ag`` command, the supervisor and every offline tool, above the services.

It may import any service's public API and ``shared``; no service imports it (the import contract in
``pyproject.toml``, checked by ``tests/test_architecture.py``). ``main`` is the ``ag`` entry point.
"""

from services.cli.main import main

__all__ = ["main"]
