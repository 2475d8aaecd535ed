"""Every committed result says where it came from: the commit, whether the tree was dirty, the versions and
the command as a person would type it again (issue 15, item 9)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

RESULTS = Path(__file__).parents[1] / "examples" / "results"
README = Path(__file__).parents[1] / "README.md"
FILES = sorted(RESULTS.rglob("*.json"))


def _origin(record: dict) -> dict:
    """A benchmark cell keeps its origin under `code`, a folder's budget under `written_by`; the rest at the top."""
    return record.get("code") or record.get("written_by") or record


@pytest.mark.parametrize("path", FILES, ids=[str(p.relative_to(RESULTS)) for p in FILES])
def test_a_committed_result_names_its_commit_versions_and_command(path):
    origin = _origin(json.loads(path.read_text()))
    assert len(origin.get("commit") or "") == 40, "a full commit hash"
    assert origin.get("dirty") is False, "made from a clean tree"
    assert origin.get("versions", {}).get("lerobot"), "the versions it ran with"
    command = origin.get("command", "")
    assert command.startswith(("lerobot-oci ", "python examples/")), f"a command to type again, not {command!r}"


def test_the_results_folder_is_not_empty():
    assert len(FILES) >= 5


def _table_after(text: str, title: str) -> list[str]:
    """The rows of the first Markdown table after the line that is `title` (a `###` heading or a bold line)."""
    lines = text.splitlines()
    start = next((i for i, line in enumerate(lines) if line.strip("#* ") == title), None)
    assert start is not None, f"no line {title!r}"
    rows = []
    for line in lines[start + 1 :]:
        if line.startswith("|"):
            rows.append(line)
        elif rows:  # the table ended
            break
    return rows


@pytest.mark.parametrize("title", ["Table I: methods", "Table II: ablations", "Beyond the paper"])
def test_the_readme_shows_the_committed_standard_report_s_tables(title):
    """The README's standard tables are copies of the report's: remaking the report without copying them fails."""
    readme = README.read_text()
    readme_section = readme[readme.index("### Results: the standard budget") :]
    report = (RESULTS / "benchmark_standard.md").read_text()
    expected = _table_after(report, title)
    assert len(expected) > 2, f"the report has no {title!r} table"
    assert _table_after(readme_section, title) == expected, (
        f"README's {title!r} differs from examples/results/benchmark_standard.md: copy the report's table"
    )
