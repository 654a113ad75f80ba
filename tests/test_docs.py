"""The documentation travels with the code: a short README, no pointers outside the repository,
and every relative link in README.md and docs/*.md leads to a file (and heading) that exists."""

from __future__ import annotations

import os
import re
import unicodedata
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import REPO

README_MAX_LINES = 149     # house rule: README.md under 150 lines; detail goes to docs/
# Directories that are not part of the repository's content (tools, caches, local output).
SKIP_DIRS = {".git", ".venv", "__pycache__", ".pytest_cache", ".mypy_cache", ".ruff_cache", ".hypothesis",
             "build", "flights", "out", "bench-results"}
TEXT_SUFFIXES = {".py", ".md", ".toml", ".sh", ".txt", ".cfg", ".ini", ".service", ".rules", ".network",
                 ".dbc", ".json", ".yml", ".yaml", ""}
# Written as pieces so this file does not match itself.
FORBIDDEN = (re.compile("DESIGN" + r"\.md"), re.compile("DESIGN" + r"\s*§"), re.compile(r"\.\./" + "shared"))
# How the work was organised is not part of the code: no issue numbers, no named helpers.
ORGANISATION = (re.compile(r"\b" + "issue" + r"s? ?#?\d", re.I), re.compile("helper" + r' "\w+"', re.I))
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def repo_text_files(root: Path = REPO) -> list[Path]:
    """Every text file of the repository (tracked or about to be), without tool and cache dirs."""
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        # .venv-NAME: a second virtualenv beside .venv (.gitignore), e.g. one with other entry points
        dirnames[:] = [d for d in dirnames if d not in SKIP_DIRS and not d.startswith(".venv-")
                       and not d.endswith(".egg-info")]
        for name in filenames:
            p = Path(dirpath) / name
            if p.suffix in TEXT_SUFFIXES or name == "Makefile":
                out.append(p)
    return sorted(out)


def repo_texts() -> Iterator[tuple[Path, str]]:
    """(path, text) of each :func:`repo_text_files` file that is UTF-8 text."""
    for p in repo_text_files():
        try:
            yield p, p.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue


def forbidden_references(text: str) -> list[str]:
    """The forbidden references found in ``text``: outside design notes and the folder beside the repo."""
    return [m.group(0) for pat in FORBIDDEN for m in pat.finditer(text)]


def heading_slugs(markdown: str) -> set[str]:
    """GitHub's anchors for the headings of a Markdown file (lower case, punctuation dropped,
    spaces → hyphens; repeated headings get -1, -2 ...)."""
    slugs: set[str] = set()
    in_code = False
    for line in markdown.splitlines():
        if line.startswith("```"):
            in_code = not in_code
            continue
        m = re.match(r"^(#{1,6})\s+(.*?)\s*#*\s*$", line)
        if in_code or not m:
            continue
        text = m.group(2).lower()
        slug = "".join(ch for ch in text if ch in " -_" or unicodedata.category(ch)[0] in "LN")
        slug = slug.replace(" ", "-")
        base, n = slug, 1
        while slug in slugs:
            slug = f"{base}-{n}"
            n += 1
        slugs.add(slug)
    return slugs


def _shown(p: Path) -> str:
    return str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(p)


def broken_links(md: Path) -> list[str]:
    """Relative links of ``md`` whose file, or heading anchor, does not exist."""
    bad = []
    text = md.read_text(encoding="utf-8")
    # links inside fenced code blocks are not links
    prose = re.sub(r"```.*?```", "", text, flags=re.S)
    for target in LINK.findall(prose):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):      # http:, https:, mailto:
            continue
        path_part, _, anchor = target.partition("#")
        dest = (md.parent / path_part).resolve() if path_part else md.resolve()
        if not dest.exists():
            bad.append(f"{_shown(md)}: {target} (no such file)")
        elif anchor and dest.suffix == ".md" and anchor not in heading_slugs(dest.read_text("utf-8")):
            bad.append(f"{_shown(md)}: {target} (no such heading)")
    return bad


def doc_files() -> list[Path]:
    return [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


def test_readme_is_short() -> None:
    n = len((REPO / "README.md").read_text(encoding="utf-8").splitlines())
    assert n <= README_MAX_LINES, f"README.md has {n} lines, at most {README_MAX_LINES}: move detail to docs/"


def test_readme_starts_with_the_two_commands() -> None:
    head = "\n".join((REPO / "README.md").read_text(encoding="utf-8").splitlines()[:8])
    assert "make hil" in head and "make test" in head


def test_no_references_outside_the_repository() -> None:
    found = []
    for p, text in repo_texts():
        found += [f"{p.relative_to(REPO)}: {hit}" for hit in forbidden_references(text)]
    assert not found, "references to notes outside the repository:\n" + "\n".join(found)


def test_design_sections_cited_in_code_exist() -> None:
    """Every "docs/design.md §N" in the repository names a section design.md has."""
    design = (REPO / "docs" / "design.md").read_text(encoding="utf-8")
    have = {int(n) for n in re.findall(r"^## (\d+)\. ", design, flags=re.M)}
    cited = re.compile(r"docs/design\.md §(\d+)")
    bad = []
    for p, text in repo_texts():
        bad += [f"{p.relative_to(REPO)}: §{n}" for n in cited.findall(text) if int(n) not in have]
    assert have and not bad, "cited sections missing from docs/design.md:\n" + "\n".join(bad)


def test_no_traces_of_how_the_work_was_organised() -> None:
    found = []
    for p, text in repo_texts():
        found += [f"{p.relative_to(REPO)}: {m.group(0)}" for pat in ORGANISATION for m in pat.finditer(text)]
    assert not found, "\n".join(found)


@pytest.mark.parametrize("md", doc_files(), ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_resolve(md: Path) -> None:
    assert not broken_links(md), "\n".join(broken_links(md))


def test_checks_catch_what_they_should(tmp_path: Path) -> None:
    """The checkers flag a planted bad reference, a dead link and a dead anchor."""
    assert forbidden_references("see " + "DESIGN" + " §4") == ["DESIGN" + " §"]
    assert forbidden_references("../" + "shared/x") and not forbidden_references("docs/design.md §4")
    assert all(any(p.search(t) for p in ORGANISATION) for t in ("(iss" + "ue 7)", "helper" + ' "logs"'))
    assert not any(p.search("helper threads; tissue 3") for p in ORGANISATION)
    assert "2-layers-and-the-dependency-rule" in heading_slugs("## 2. Layers and the dependency rule\n")
    assert "1-offline-simulation-agro-sim" in heading_slugs("## 1. Offline simulation: `agro sim`\n")
    (tmp_path / "design.md").write_text("# D\n\n## 2. Layers\n", encoding="utf-8")
    probe = tmp_path / "probe.md"
    probe.write_text("[a](design.md#2-layers) [b](missing.md) [c](design.md#no-such) [d](https://x.org/y)\n"
                     "```\n[e](also-missing.md)\n```\n", encoding="utf-8")
    bad = broken_links(probe)
    assert len(bad) == 2 and "missing.md" in bad[0] and "no-such" in bad[1]


# ------------------------------------------------------------------ facts stated once ---
def _table_rows(text: str, header_start: str) -> list[list[str]]:
    lines = text.splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith(header_start))
    rows = []
    for line in lines[i + 2:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    return rows


def test_one_exit_code_table_and_it_matches_the_code() -> None:
    """docs/operations.md §3 is the only exit-code table; README and can-drivers.md link to it.
    Old: README, operations.md and can-drivers.md each had one, and they disagreed (operations.md
    lacked agro run's 3)."""
    from firmware_py.cli import build_parser
    from firmware_py.commands.run import EXIT_FAULT, EXIT_NEVER_ARMED

    ops = (REPO / "docs" / "operations.md").read_text(encoding="utf-8")
    header = "| command | 0 | 1 | 2 | 3 | 4 | 130 |"
    assert ops.count(header) == 1
    rows = {r[0]: r[1:] for r in _table_rows(ops, header)}
    run = rows["`agro run`"]
    assert EXIT_FAULT == 3 and "FAULT" in run[3] and EXIT_NEVER_ARMED == 4 and "never armed" in run[4]
    assert run[5] != "—"
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert {f"`agro {c}`" for c in sub.choices} <= set(rows)
    for p in doc_files():
        if p.name == "operations.md":
            continue
        text = p.read_text(encoding="utf-8")
        assert not re.search(r"^\|[^\n]*\bexit status\b[^\n]*\|$", text, flags=re.M | re.I), p.name
        assert not re.search(r"^\| *(status|0) *\|[^\n]*\| *(130|3) *\|", text, flags=re.M), p.name
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    assert "docs/operations.md#3-exit-codes" in readme


def test_readme_states_no_figure_results_md_does_not_record() -> None:
    """Dated results live in docs/results.md (the README quoted 296 ms while agro sim gave 267). The
    README's one dated table, the law table of a 1 000-throw campaign, links to results.md, and every
    percentage in it is recorded there."""
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    results = (REPO / "docs" / "results.md").read_text(encoding="utf-8")
    assert not re.search(r"\b\d+ ms \(`agro sim`\)", readme)
    assert "docs/results.md" in readme
    dated = [ln for ln in readme.splitlines() if re.search(r"\b20\d\d-\d\d-\d\d\b", ln)]
    assert len(dated) == 1 and "docs/results.md" in dated[0] and "agro campaign --throws 1000" in dated[0]
    table = readme[readme.index(dated[0]):].split("\n\n")[0]
    figures = re.findall(r"\b\d+\.\d %", table)
    assert figures and all(f in results for f in figures), figures
