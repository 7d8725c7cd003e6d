"""The architecture as checks that fail when it erodes: three layers, independent services, same-shaped folders.

The layers are a contract in ``pyproject.toml`` (``[tool.importlinter]``): the tools (``services.cli``) above the seven
services, the services above ``shared``; a service imports no other service except a published client
(``services.render.farm`` for fusion), and ``shared`` imports no service. import-linter reads the real import graph.
"""

from __future__ import annotations

import ast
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
        f"services/{service}/{n}"
        for n in ("__main__.py", "service.py", "README.md")
        if not (folder / n).is_file()
    ]
    # The config table's model sits in the bottom layer (docs/architecture.md, "Config"): the schema imports no service.
    if not (ROOT / "shared" / "settings" / f"{service}.py").is_file():
        missing.append(f"shared/settings/{service}.py")
    assert not missing, f"services/{service} lacks {missing}"


def test_no_source_file_is_longer_than_the_limit():
    long = [
        f"{path.relative_to(ROOT)} ({count} lines)"
        for package in ("services", "shared")
        for path in (ROOT / package).rglob("*.py")
        if (count := len(path.read_text().splitlines())) > MAX_LINES
    ]
    assert not long, f"split these by idea: {long}"


def _slow_tests(path: Path) -> list[ast.FunctionDef | ast.AsyncFunctionDef]:
    """The tests of ``path`` in the slow tier: marked ``slow`` themselves or by the module's ``pytestmark``."""
    tree = ast.parse(path.read_text())
    module = any(
        isinstance(node, ast.Assign)
        and any(isinstance(t, ast.Name) and t.id == "pytestmark" for t in node.targets)
        and "slow" in ast.unparse(node.value)
        for node in tree.body
    )
    return [
        node
        for node in tree.body
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
        and node.name.startswith("test")
        and (module or any("mark.slow" in ast.unparse(d) for d in node.decorator_list))
    ]


def test_every_slow_test_says_why_it_must_be_slow():
    """The two tiers (README, "Tests"): ``-m "not slow"`` is every module's unit and contract tests; a test in the
    slow tier says in its docstring why it cannot be in the fast one (``Slow: ...``)."""
    slow = [(path, node) for path in sorted((ROOT / "tests").glob("test_*.py")) for node in _slow_tests(path)]
    assert slow  # the tier exists
    silent = [
        f"{path.name}::{node.name}" for path, node in slow if "Slow:" not in (ast.get_docstring(node) or "")
    ]
    assert not silent, f"say why these are slow (a 'Slow: ...' sentence in the docstring): {silent}"


# ------------------------------------------------------------------------------------------------ import cycles


def _modules(root: Path, packages: tuple[str, ...]) -> dict[str, Path]:
    """Dotted module name -> file, for every module of ``packages`` under ``root`` (a package is its __init__)."""
    found = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def _imported(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The project modules ``name`` imports anywhere in its file: at the top, inside functions (lazy) and under
    ``if TYPE_CHECKING`` alike; relative imports resolved; ``from package import module`` is that module."""
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    targets = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(
                    package[: len(package) - node.level + 1] + ([node.module] if node.module else [])
                )
            else:
                base = node.module or ""
            targets += [
                f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base for alias in node.names
            ]
    imported = set()
    for target in targets:
        while target and target not in known:  # a name inside a module: the module
            target = target.rpartition(".")[0]
        if target and target != name:
            imported.add(target)
    return imported


def _import_cycles(root: Path, packages: tuple[str, ...]) -> list[frozenset[str]]:
    """The import cycles among the modules of ``packages``: the strongly connected components of the import graph
    with more than one module (Tarjan's algorithm)."""
    known = _modules(root, packages)
    graph = {name: sorted(_imported(name, path, known)) for name, path in known.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(frozenset(component))

    for name in sorted(graph):
        if name not in index:
            visit(name)
    return cycles


def test_no_modules_import_each_other_in_a_cycle():
    """No import cycles between modules (issue 31 §2): the imports inside a package run one way. Typing-only
    imports count: a cycle hidden behind ``TYPE_CHECKING`` is still two modules that need each other."""
    cycles = sorted(sorted(c) for c in _import_cycles(ROOT, ("services", "shared")))
    assert not cycles, f"make the imports of these run one way: {cycles}"


def test_the_cycle_check_catches_runtime_lazy_and_typing_only_cycles(tmp_path):
    package = tmp_path / "pkg"
    (package / "sub").mkdir(parents=True)
    files = {
        "__init__.py": "",
        "a.py": "from pkg import b\n",  # runtime, absolute
        "b.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .a import A\n",  # typing-only
        "c.py": "import pkg.a\n",  # imports into the cycle, is not in it
        "sub/__init__.py": "",
        "sub/d.py": "def f():\n    from ..e import g\n",  # lazy, relative, across a level
        "e.py": "from pkg.sub.d import f\nimport os\n",
    }
    for name, text in files.items():
        (package / name).write_text(text)
    assert sorted(sorted(c) for c in _import_cycles(tmp_path, ("pkg",))) == [
        ["pkg.a", "pkg.b"],
        ["pkg.e", "pkg.sub.d"],
    ]
    (package / "b.py").write_text("import os\n")
    (package / "sub" / "d.py").write_text("def f():\n    pass\n")
    assert _import_cycles(tmp_path, ("pkg",)) == []
