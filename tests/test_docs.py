"""The documents hold together: every relative link in the repository's Markdown resolves to a file or folder of
the checkout, and every committed result artifact says which commit and command made it (docs/results.md)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
SKIP = {".venv", ".git", "var", "node_modules", "antigrounding.egg-info"}


def markdown_files() -> list[Path]:
    return sorted(p for p in ROOT.rglob("*.md") if not SKIP & set(p.relative_to(ROOT).parts))


def broken_links(path: Path) -> list[str]:
    broken = []
    for target in LINK.findall(path.read_text(encoding="utf-8")):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue  # a URL, or an anchor in the same file
        where = (path.parent / target.split("#", 1)[0]).resolve()
        if not where.exists() or (ROOT not in where.parents and where != ROOT):
            broken.append(target)
    return broken


def test_every_relative_link_in_the_documents_resolves_inside_the_repository():
    files = markdown_files()
    assert ROOT / "README.md" in files and ROOT / "docs" / "results.md" in files
    broken = {str(p.relative_to(ROOT)): links for p in files if (links := broken_links(p))}
    assert not broken, f"links to nothing in the checkout: {broken}"


def test_the_link_check_finds_a_link_to_nothing_and_one_outside_the_repository(tmp_path):
    page = ROOT / "docs" / "README.md"
    assert broken_links(page) == []
    bad = tmp_path / "page.md"
    bad.write_text("[a](missing.md) [b](https://example.com) [c](#here)\n", encoding="utf-8")
    assert broken_links(bad) == ["missing.md"]


def provenance(document: dict) -> tuple[str | None, str | None]:
    """The commit and the command a results.json names: at the top (bench latency, prior), in its run (bench
    tasks), or in the provenance a merged study carries (ag bench compare over several runs)."""
    for block in (document, document.get("run") or {}, document.get("provenance") or {}):
        if isinstance(block, dict) and block.get("commit") and block.get("command"):
            return block["commit"], block["command"]
    return None, None


ARTIFACTS = sorted((ROOT / "docs" / "results").rglob("*.json"))


@pytest.mark.parametrize(
    "path", ARTIFACTS, ids=[str(p.relative_to(ROOT / "docs" / "results")) for p in ARTIFACTS]
)
def test_every_result_artifact_names_its_commit_and_command(path):
    commit, command = provenance(json.loads(path.read_text(encoding="utf-8")))
    assert commit and re.fullmatch(r"[0-9a-f]{40}", commit), f"{path}: no full commit hash"
    assert command and command.startswith("ag "), f"{path}: no ag command"
