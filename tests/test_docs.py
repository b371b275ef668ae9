"""The README is the front door and the docs/ pages hold the reference: every relative link
resolves (file and anchor), every page is reachable from the README, and the README stays short."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = sorted((ROOT / "docs").glob("*.md"))
MAX_README_LINES = 350

FENCE = re.compile(r"^\s*(```|~~~)")
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
CODE_SPAN = re.compile(r"`[^`\n]*`")


def prose(path: Path) -> list[tuple[int, str]]:
    """The lines of a markdown file outside fenced code blocks, with their numbers."""
    out, fenced = [], False
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
        elif not fenced:
            out.append((n, line))
    return out


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = CODE_SPAN.sub(lambda m: m.group(0)[1:-1], heading.strip()).lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for _, line in prose(path):
        m = re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            s = slug(m.group(1))
            k = seen.get(s, 0)
            seen[s] = k + 1
            out.add(s if k == 0 else f"{s}-{k}")
    return out


def links(path: Path) -> list[tuple[int, str]]:
    """Relative link targets of a markdown file (code spans and fenced blocks are not links)."""
    out = []
    for n, line in prose(path):
        for m in LINK.finditer(CODE_SPAN.sub("", line)):
            target = m.group(1)
            if not re.match(r"[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto: ...
                out.append((n, target))
    return out


def broken(path: Path, root: Path = ROOT) -> list[str]:
    bad = []
    for n, target in links(path):
        file, _, anchor = target.partition("#")
        dest = (path.parent / file).resolve() if file else path
        where = f"{path.relative_to(root)}:{n}: {target}"
        if not dest.exists():
            bad.append(f"{where} (no such file)")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            bad.append(f"{where} (no heading '{anchor}' in {dest.relative_to(root)})")
    return bad


@pytest.mark.parametrize("path", [README, *PAGES], ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves_to_a_file_and_its_heading(path: Path) -> None:
    assert broken(path) == []


def test_the_readme_is_a_front_door_of_at_most_350_lines() -> None:
    n = len(README.read_text().splitlines())
    assert n <= MAX_README_LINES, f"README.md has {n} lines; move reference material to a docs/ page"


def test_the_readme_starts_with_the_two_commands_and_links_every_docs_page() -> None:
    text = README.read_text()
    first = text.index("```sh")
    assert "./dev demo" in text[first:first + 400] and "./dev test" in text[first:first + 400]
    linked = {(README.parent / t.partition("#")[0]).resolve() for _, t in links(README)}
    assert [p.name for p in PAGES if p.resolve() not in linked] == []


def test_the_checker_sees_a_broken_file_and_a_broken_anchor(tmp_path: Path) -> None:
    (tmp_path / "b.md").write_text("# Hello, `world` (again)\n\n## Hello, world again\n")
    page = tmp_path / "a.md"
    page.write_text("[ok](b.md#hello-world-again) [ok2](b.md#hello-world-again-1) [self](#top)\n# Top\n"
                    "[gone](c.md) [bad](b.md#nope) `[code](x.md)`\n```\n[fenced](y.md)\n```\n[web](https://x.org)\n")
    assert broken(page, tmp_path) == ["a.md:3: c.md (no such file)", "a.md:3: b.md#nope (no heading 'nope' in b.md)"]


def test_nothing_in_the_repository_cites_a_file_outside_it() -> None:
    # spelled in pieces so that this file does not match itself
    outside = re.compile("|".join([r"\bSPEC" + r"(\.md| section)", r"\bDESIGN" + r"\.md", r"\bSTYLE" + r"\.md",
                                   "/work/" + "shared"]))
    skip = {".venv", ".git", "build", "test-output", "node_modules", "__pycache__"}
    hits = []
    for p in ROOT.rglob("*"):
        if p.suffix not in {".py", ".md", ".toml", ".json5", ".service", ".c", ".h", ".cpp", ".ino", ".def", ".sh"}:
            continue
        if any(part in skip or part.startswith(".") for part in p.relative_to(ROOT).parts[:-1]) or not p.is_file():
            continue
        for n, line in enumerate(p.read_text(errors="replace").splitlines(), 1):
            if outside.search(line):
                hits.append(f"{p.relative_to(ROOT)}:{n}: {line.strip()}")
    assert hits == []
