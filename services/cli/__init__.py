"""The tools layer: the ``ag`` command, the supervisor and every offline tool, above the services.

It may import any service's public API and ``shared``; no service imports it (the import contract in
``pyproject.toml``, checked by ``tests/test_architecture.py``). ``main`` is the ``ag`` entry point.
"""

from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    """The ``ag`` command. Imported when called: a tool run as ``python -m services.cli.<tool>`` (the fake UR
    controller a test starts, a bench's child) then loads only what it uses, not every command's modules."""
    from services.cli.main import main as ag

    return ag(argv)


__all__ = ["main"]
