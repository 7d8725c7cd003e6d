"""The documents hold together: every relative link in the repository's Markdown resolves to a file or folder of
the checkout (and an anchor in it to one of its headings), the README is a guide a newcomer reads in ten minutes
(issue 31 §1: short, with a table of contents), and every committed result artifact says which commit and command
made it (docs/results.md)."""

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


def slug(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, punctuation dropped (backticks, colons, parentheses,
    apostrophes, dashes other than '-'), spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def headings(path: Path) -> list[tuple[int, str]]:
    """(level, text) of every ATX heading outside fenced code (indented code cannot start with '#')."""
    found, fenced = [], False
    for line in path.read_text(encoding="utf-8").split("\n"):
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and (m := re.match(r"^(#{1,6}) +(.*?)(?: +#+)? *$", line)):
            found.append((len(m.group(1)), m.group(2)))
    return found


def anchors(path: Path) -> set[str]:
    """Every anchor a page has: its headings' slugs, a repeated one numbered as GitHub numbers it (-1, -2 ...)."""
    out, seen = set(), {}
    for _, text in headings(path):
        s = slug(text)
        out.add(s if s not in seen else f"{s}-{seen[s]}")
        seen[s] = seen.get(s, 0) + 1
    return out


def broken_anchors(path: Path) -> list[str]:
    """Links whose '#anchor' names no heading of the Markdown page they point at (this page for '#...')."""
    broken = []
    for target in LINK.findall(path.read_text(encoding="utf-8")):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or "#" not in target:
            continue
        page, anchor = target.split("#", 1)
        where = (path.parent / page).resolve() if page else path
        if where.is_file() and where.suffix == ".md" and anchor not in anchors(where):
            broken.append(target)
    return broken


def test_every_anchor_a_document_links_to_is_a_heading_of_its_page(tmp_path):
    broken = {str(p.relative_to(ROOT)): links for p in markdown_files() if (links := broken_anchors(p))}
    assert not broken, f"anchors that name no heading: {broken}"
    page = tmp_path / "page.md"
    page.write_text(
        "# A `b`: c (d)\n\n## Re-sync's cost\n\n## Re-sync's cost\n\n```\n# not a heading\n```\n"
        "[x](#a-b-c-d) [y](#re-syncs-cost-1) [z](#not-a-heading) [w](page.md#nowhere)\n",
        encoding="utf-8",
    )
    assert broken_anchors(page) == ["#not-a-heading", "page.md#nowhere"]


README_LINES = 250
LINE_WIDTH = 120


def test_the_readme_is_a_guide_short_narrow_and_with_a_table_of_contents():
    """Issue 31 §1: the README is read in ten minutes. At most 250 lines, none over 120 characters, and a table of
    contents near the top that links every '## ' section; the detail lives in docs/ and the service READMEs."""
    readme = ROOT / "README.md"
    lines = readme.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_LINES, f"README.md has {len(lines)} lines (at most {README_LINES})"
    wide = [(n, len(line)) for n, line in enumerate(lines, 1) if len(line) > LINE_WIDTH]
    assert not wide, f"README.md lines over {LINE_WIDTH} characters (line, length): {wide}"
    sections = [text for level, text in headings(readme) if level == 2]
    assert sections and sections[0] == "Contents", "the table of contents is the first section"
    contents = "\n".join(lines[lines.index("## Contents") : lines.index(f"## {sections[1]}")])
    linked = set(re.findall(r"\]\(#([^)\s]+)\)", contents))
    missing = [s for s in sections[1:] if slug(s) not in linked]
    assert not missing, f"sections the table of contents does not link: {missing}"
    assert lines.index("## Contents") < 30, "the table of contents is near the top"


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
    # An ag command (a bench, a study), or the README's test command for the suite's own timings.
    made_by = ("ag ", ".venv/bin/python -m pytest")
    assert command and command.startswith(made_by), f"{path}: no ag or test command"
