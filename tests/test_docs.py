"""The README is the front door and the site under docs/ holds the rest (issue 23).

Fast checks that need neither MkDocs nor a build: the README stays short, every figure its headline
table quotes is on the figures page (the same row, and its numbers in the page's own sections, with
their command), and every page under docs/ is in mkdocs.yml's nav (so none is reachable only by
guessing its address). `mkdocs build --strict` itself (broken links and anchors, pages left out of
the nav) runs in .ci/run; the last test runs it here too when MkDocs is installed.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml", reason="PyYAML (the test extra, or MkDocs) is needed to read mkdocs.yml")

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
FIGURES = DOCS / "figures.md"
MKDOCS_YML = ROOT / "mkdocs.yml"

README_MAX_LINES = 200
HEADLINE_HEADING = "## Headline figures"
NUMBER = re.compile(r"\d+(?:[.,]\d+)*")


def section_table_rows(text: str, heading: str) -> list[str]:
    """The table rows (header and separator left out) of the first table after ``heading``."""
    lines = text.splitlines()
    starts = [i for i, line in enumerate(lines) if line.startswith(heading)]
    if not starts:
        return []
    rows: list[str] = []
    for line in lines[starts[0] + 1:]:
        if line.startswith("#"):
            break
        if line.startswith("|"):
            rows.append(line.rstrip())
        elif rows:
            break
    return rows[2:]  # without the header and its |---| line


def has_number(text: str, number: str) -> bool:
    """``number`` occurs in ``text`` as a whole number (94 is not in 0.94 or 194)."""
    return re.search(rf"(?<![\d.,]){re.escape(number)}(?![\d]|[.,]\d)", text) is not None


def cells(row: str) -> list[str]:
    return [c.strip() for c in re.split(r"(?<!\\)\|", row.strip().strip("|"))]


def nav_pages(nav) -> list[str]:
    """Every page file named in a MkDocs nav (nested sections, "Title: page.md" or bare "page.md")."""
    out: list[str] = []
    if isinstance(nav, str):
        out.append(nav)
    elif isinstance(nav, list):
        for item in nav:
            out += nav_pages(item)
    elif isinstance(nav, dict):
        for value in nav.values():
            out += nav_pages(value)
    return [p for p in out if not re.match(r"^[a-z]+://", p)]


def load_mkdocs_yml() -> dict:
    # mkdocs.yml may use MkDocs' own tags (!ENV, !!python/name:...): read them as plain values.
    class Loader(yaml.SafeLoader):
        pass

    Loader.add_multi_constructor("", lambda loader, suffix, node: None)
    return yaml.load(MKDOCS_YML.read_text(), Loader=Loader)


def test_the_readme_is_at_most_200_lines():
    n = len(README.read_text().splitlines())
    assert n <= README_MAX_LINES, f"README.md has {n} lines (at most {README_MAX_LINES}: move the detail into docs/)"


def test_the_readme_has_the_two_quick_start_commands():
    text = README.read_text()
    assert ("python3 -m venv .venv && .venv/bin/pip install -e '.[test]' && .venv/bin/cablebot run") in text
    assert ".venv/bin/python -m pytest" in text


def test_the_readme_links_into_the_site_and_every_link_resolves():
    text = README.read_text()
    assert "pip install -e '.[docs]' && mkdocs serve" in text
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    local = [link.split("#")[0] for link in links if not re.match(r"^[a-z]+://", link)]
    assert any(link.startswith("docs/") for link in local), "the README links into no page of docs/"
    broken = [link for link in local if link and not (ROOT / link).is_file()]
    assert not broken, f"README.md links to files that do not exist: {broken}"


def test_every_headline_figure_of_the_readme_is_on_the_figures_page_with_its_command():
    rows = section_table_rows(README.read_text(), HEADLINE_HEADING)
    assert len(rows) >= 3, f"README.md: no headline table under {HEADLINE_HEADING!r}"
    figures = FIGURES.read_text()
    headline_rows = set(section_table_rows(figures, HEADLINE_HEADING))
    # The figures page without its headline table: the sections where each figure is explained.
    body = "\n".join(line for line in figures.splitlines() if line.rstrip() not in headline_rows)
    body = " ".join(body.split())
    for row in rows:
        what, figure, command, machine = cells(row)[:4]
        assert row in headline_rows, f"README headline row not in docs/figures.md's headline table:\n{row}"
        assert command.startswith("`") and command.endswith("`"), f"no command for {what!r}: {command!r}"
        assert re.search(r"\b20\d\d-\d\d-\d\d\b", machine), f"no date for {what!r}: {machine!r}"
        for number in NUMBER.findall(figure):
            assert has_number(body, number), f"{what!r}: {number} of {figure!r} is in no section of docs/figures.md"


def test_the_headline_check_catches_a_figure_that_is_not_on_the_figures_page(tmp_path):
    """The check can fail: a row whose figure is nowhere else on the page is caught."""
    row = "| a figure | 12345.6 mm | `cablebot run` | dev VM, 2026-12-23 |"
    page = f"# f\n\n{HEADLINE_HEADING}\n\n| what | figure | command | machine, date |\n|---|---|---|---|\n{row}\n"
    rows = section_table_rows(page, HEADLINE_HEADING)
    assert rows == [row]
    body = " ".join(line for line in page.splitlines() if line not in rows)
    assert not all(has_number(body, n) for n in NUMBER.findall(cells(row)[1]))
    assert has_number("rms 0.94 / 2.74 mm", "2.74") and not has_number("rms 0.94 / 2.74 mm", "94")


def test_every_page_under_docs_is_in_the_nav_and_every_nav_entry_exists():
    config = load_mkdocs_yml()
    assert config.get("theme", {}).get("name") == "material"
    listed = nav_pages(config["nav"])
    assert len(listed) == len(set(listed)), f"a page is twice in the nav: {listed}"
    pages = sorted(p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md"))
    missing = [p for p in pages if p not in listed]
    assert not missing, f"pages under docs/ not in mkdocs.yml's nav (unreachable): {missing}"
    absent = [p for p in listed if not (DOCS / p).is_file()]
    assert not absent, f"nav entries of mkdocs.yml with no file under docs/: {absent}"


def test_strict_validation_is_configured():
    """--strict fails only on warnings: omitted pages, broken links and anchors must be warnings."""
    v = load_mkdocs_yml().get("validation", {})
    assert v.get("nav", {}).get("omitted_files") == "warn"
    assert v.get("nav", {}).get("not_found") == "warn"
    assert v.get("links", {}).get("not_found") == "warn"
    assert v.get("links", {}).get("anchors") == "warn"


def test_nav_pages_reads_nested_sections():
    nav = [{"Home": "index.md"}, {"Section": [{"A": "a.md"}, "b.md", {"Sub": [{"C": "c/d.md"}]}]},
           {"External": "https://example.org/"}]
    assert nav_pages(nav) == ["index.md", "a.md", "b.md", "c/d.md"]


def test_mkdocs_build_strict(tmp_path):
    """The site builds with no warning (the build .ci/run runs), where MkDocs is installed."""
    pytest.importorskip("mkdocs", reason="MkDocs not installed (pip install -e '.[docs]'); .ci/run builds the site")
    pytest.importorskip("material", reason="mkdocs-material not installed (pip install -e '.[docs]')")
    exe = shutil.which("mkdocs", path=str(Path(sys.executable).parent)) or shutil.which("mkdocs")
    cmd = [exe] if exe else [sys.executable, "-m", "mkdocs"]
    res = subprocess.run(cmd + ["build", "--strict", "--site-dir", str(tmp_path / "site")], cwd=ROOT,
                         capture_output=True, text=True, timeout=300,
                         env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert res.returncode == 0, res.stderr[-3000:]
