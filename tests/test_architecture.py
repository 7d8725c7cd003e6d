"""The architecture as checks that fail when it erodes: three layers, independent services, same-shaped folders.

The layers are a contract in ``pyproject.toml`` (``[tool.importlinter]``): the tools (``services.cli``) above the seven
services, the services above ``shared``; a service imports no other service except a published client
(``services.render.farm`` for fusion), and ``shared`` imports no service. import-linter reads the real import graph.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SERVICES = ("twin", "render", "evaluator", "fusion", "executor", "control", "perception")
MAX_LINES = 800


def test_the_import_contract_holds():
    result = subprocess.run(
        [str(Path(sys.executable).with_name("lint-imports")), "--no-cache"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-2000:]
    assert "2 kept, 0 broken" in result.stdout


@pytest.mark.parametrize("service", SERVICES)
def test_every_service_folder_has_the_same_shape(service):
    folder = ROOT / "services" / service
    missing = [
        n for n in ("__main__.py", "config.py", "service.py", "README.md") if not (folder / n).is_file()
    ]
    assert not missing, f"services/{service} lacks {missing}"


def test_no_source_file_is_longer_than_the_limit():
    long = [
        f"{path.relative_to(ROOT)} ({count} lines)"
        for package in ("services", "shared")
        for path in (ROOT / package).rglob("*.py")
        if (count := len(path.read_text().splitlines())) > MAX_LINES
    ]
    assert not long, f"split these by idea: {long}"
