"""The documentation: generated pages are current, tables render, relative links resolve."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from umeda_flwr import config_docs
from umeda_flwr.config import run_config_keys

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
MARKDOWN = [README, *sorted((ROOT / "docs").glob("*.md"))]
README_MAX_LINES = 150

_DELIMITER_CELL = re.compile(r"^:?-+:?$")
_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_EXTERNAL = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")  # http:, https:, mailto:, ...


def _outside_fences(text: str) -> list[tuple[int, str]]:
    """(line number, line) of every line outside fenced code blocks."""
    lines: list[tuple[int, str]] = []
    fence: str | None = None
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.lstrip()
        marker = stripped[:3]
        if fence is None and marker in ("```", "~~~"):
            fence = marker
            continue
        if fence is not None:
            if stripped.startswith(fence):
                fence = None
            continue
        lines.append((number, line))
    return lines


def _strip_code_spans(line: str) -> str:
    """The line with every inline code span blanked out (same length)."""
    out = []
    i = 0
    while i < len(line):
        if line[i] == "`":
            run = len(line[i:]) - len(line[i:].lstrip("`"))
            close = line.find("`" * run, i + run)
            while close != -1 and line[close + run : close + run + 1] == "`":
                close = line.find("`" * run, close + run + 1)
            if close != -1:
                out.append(" " * (close + run - i))
                i = close + run
                continue
            out.append("`" * run)
            i += run
            continue
        out.append(line[i])
        i += 1
    return "".join(out)


def split_cells(row: str) -> list[str]:
    """Cells of one table row: split on unescaped pipes outside code spans."""
    masked = _strip_code_spans(row)
    cells: list[str] = []
    start = 0
    for i, ch in enumerate(masked):
        if ch == "|" and (i == 0 or masked[i - 1] != "\\"):
            cells.append(row[start:i])
            start = i + 1
    cells.append(row[start:])
    stripped = row.strip()
    # A leading pipe opens the row and a trailing (unescaped) one closes it.
    if stripped.startswith("|"):
        cells = cells[1:]
    if stripped.endswith("|") and not stripped.endswith("\\|") and cells:
        cells = cells[:-1]
    return [c.strip() for c in cells]


def table_errors(text: str, name: str = "<text>") -> list[str]:
    """Every problem with the markdown tables in ``text``; empty when all render."""
    errors: list[str] = []
    blocks: list[list[tuple[int, str]]] = []
    previous = -2
    for number, line in _outside_fences(text):
        if line.lstrip().startswith("|"):
            if number == previous + 1 and blocks:
                blocks[-1].append((number, line))
            else:
                blocks.append([(number, line)])
            previous = number
    for block in blocks:
        first = block[0][0]
        header = split_cells(block[0][1])
        if len(block) < 2:
            errors.append(f"{name}:{first}: table row without a header and delimiter row")
            continue
        delimiter = split_cells(block[1][1])
        if not delimiter or not all(_DELIMITER_CELL.match(c) for c in delimiter):
            errors.append(
                f"{name}:{first}: the line after a table's first row is not a delimiter row "
                f"(| --- | ... |): a table split by a blank line, or a missing header"
            )
            continue
        for number, line in block[1:]:
            cells = split_cells(line)
            if len(cells) != len(header):
                errors.append(f"{name}:{number}: {len(cells)} cells, the header has {len(header)}")
    return errors


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lowercase, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link's text only
    text = text.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading anchor of a markdown file (repeated headings get -1, -2, ...)."""
    seen: dict[str, int] = {}
    result: set[str] = set()
    for _, line in _outside_fences(path.read_text(encoding="utf-8")):
        match = re.match(r"^ {0,3}#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not match:
            continue
        base = slug(match.group(1))
        count = seen.get(base, 0)
        seen[base] = count + 1
        result.add(base if count == 0 else f"{base}-{count}")
    return result


def link_errors(path: Path) -> list[str]:
    """Every relative link of ``path`` whose file or heading does not exist."""
    errors: list[str] = []
    for number, line in _outside_fences(path.read_text(encoding="utf-8")):
        for match in _LINK.finditer(_strip_code_spans(line)):
            target = match.group(1)
            if _EXTERNAL.match(target):
                continue
            file_part, _, anchor = target.partition("#")
            resolved = (path.parent / file_part).resolve() if file_part else path
            where = f"{path.name}:{number}: link {target!r}"
            if not resolved.exists():
                errors.append(f"{where}: no file {resolved}")
                continue
            if anchor and resolved.suffix == ".md" and anchor not in anchors(resolved):
                errors.append(f"{where}: no heading with anchor #{anchor} in {resolved.name}")
    return errors


def test_configuration_page_is_generated_from_the_code() -> None:
    page = ROOT / "docs" / "configuration.md"
    assert page.read_text(encoding="utf-8") == config_docs.render(), (
        "docs/configuration.md is out of date: run `python -m umeda_flwr.config_docs --write`"
    )


def test_every_run_config_key_has_a_description() -> None:
    keys = set(run_config_keys())
    described = set(config_docs.KEY_HELP)
    assert described == keys, (
        f"keys without a description in umeda_flwr/config_docs.py KEY_HELP: "
        f"{sorted(keys - described)}; descriptions of keys that do not exist: "
        f"{sorted(described - keys)}"
    )
    assert all(text.strip() for text in config_docs.KEY_HELP.values())


def test_configuration_page_lists_every_key_with_its_default() -> None:
    page = config_docs.render()
    for key in run_config_keys():
        assert f"| `{key}` |" in page
    assert '| `strategy` | `"umeda"` |' in page
    assert "| `privacy.delta` | `1e-05` |" in page
    assert "| `num-server-rounds` | `20` |" in page


def test_format_default_writes_toml_values() -> None:
    assert config_docs.format_default("umeda") == '"umeda"'
    assert config_docs.format_default("") == '""'
    assert config_docs.format_default(1e-5) == "1e-05"
    assert config_docs.format_default(50.0) == "50.0"
    assert config_docs.format_default(-1) == "-1"
    assert config_docs.format_default(True) == "true"


def test_readme_is_short() -> None:
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, (
        f"README.md has {len(lines)} lines, at most {README_MAX_LINES}: move sections to docs/"
    )


def test_readme_keeps_the_quickstart_commands() -> None:
    # .ci/run runs the README's test command literally.
    text = README.read_text(encoding="utf-8")
    assert (
        'python3 -m venv .venv && .venv/bin/pip install -q -c constraints.txt -e ".[test]" '
        "&& .venv/bin/python -m pytest -q\n" in text
    )


@pytest.mark.parametrize("path", MARKDOWN, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_table_renders(path: Path) -> None:
    assert table_errors(path.read_text(encoding="utf-8"), path.name) == []


@pytest.mark.parametrize("path", MARKDOWN, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_resolves(path: Path) -> None:
    assert link_errors(path) == []


def test_table_checker_accepts_good_tables() -> None:
    good = (
        "| key | default | meaning |\n"
        "| --- | :---: | ---: |\n"
        "| `a|b` | 1 | pipe in code |\n"
        "| c | 2 | escaped \\| pipe |\n"
        "\n"
        "```\n"
        "| not | a table in a fence\n"
        "```\n"
    )
    assert table_errors(good) == []


@pytest.mark.parametrize(
    ("sample", "problem"),
    [
        # A blank line splits the table: the second part has no delimiter row.
        (
            "| a | b |\n| --- | --- |\n| 1 | 2 |\n\n| 3 | 4 |\n| 5 | 6 |\n",
            "not a delimiter row",
        ),
        ("| a | b |\n| --- | --- |\n| 1 | 2 | 3 |\n", "3 cells, the header has 2"),
        ("| a | b |\n| 1 | 2 |\n", "not a delimiter row"),
        ("| a | b |\n| --- |\n", "1 cells, the header has 2"),
        ("| lonely row |\n", "without a header"),
    ],
)
def test_table_checker_rejects_broken_tables(sample: str, problem: str) -> None:
    errors = table_errors(sample)
    assert errors, sample
    assert any(problem in e for e in errors), errors


def test_slug_follows_github() -> None:
    assert slug("Results on the embedded default") == "results-on-the-embedded-default"
    assert slug("Main table (Table main)") == "main-table-table-main"
    assert slug("The paper's claims") == "the-papers-claims"
    assert slug("`data.`") == "data"


def test_link_checker_rejects_missing_files_and_headings(tmp_path: Path) -> None:
    (tmp_path / "other.md").write_text("# Other\n\n## A section\n", encoding="utf-8")
    page = tmp_path / "page.md"
    page.write_text(
        "# Page\n\n"
        "[ok](other.md#a-section) [ok](#page) [ok](https://example.org/x#y) `[no](gone.md)`\n"
        "[bad file](gone.md)\n"
        "[bad anchor](other.md#no-such-section)\n"
        "[bad local](#nowhere)\n"
        "```\n[in a fence](gone.md)\n```\n",
        encoding="utf-8",
    )
    errors = link_errors(page)
    assert len(errors) == 3, errors
    assert "gone.md" in errors[0]
    assert "#no-such-section" in errors[1]
    assert "#nowhere" in errors[2]
