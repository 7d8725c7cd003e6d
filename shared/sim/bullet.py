"""PyBullet, imported without the build-time banner it prints: every module takes ``pb`` from here.

Importing pybullet writes "pybullet build time: ..." with C ``printf`` to the process's stderr. In every service
process, and in ``ag``'s output (the services' output is the terminal's stderr), that is noise before the first
useful line. While pybullet loads, stderr's file descriptor points at /dev/null; a failing import still raises its
Python exception, which is reported after the descriptor is back.
"""

from __future__ import annotations

import os
import sys

__all__ = ["connect_direct", "pb"]

sys.stderr.flush()
_saved = os.dup(2)
_devnull = os.open(os.devnull, os.O_WRONLY)
try:
    os.dup2(_devnull, 2)
    import pybullet as pb
finally:
    os.dup2(_saved, 2)
    os.close(_saved)
    os.close(_devnull)


def connect_direct() -> int:
    """A new headless (``DIRECT``) PyBullet client."""
    return pb.connect(pb.DIRECT)
