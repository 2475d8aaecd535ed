"""Every committed result says where it came from: the commit, whether the tree was dirty, the versions and
the command as a person would type it again (issue 15, item 9)."""

from __future__ import annotations

import json
import re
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


def _rounds_to(shown: str, value: float) -> bool:
    """Whether a figure as printed ("+2.7", "0.38", "-6") is `value` rounded to the digits it shows."""
    decimals = len(shown.partition(".")[2])
    return abs(float(shown) - value) <= 0.5 * 10**-decimals + 1e-9


def _table_rows(text: str, header: str) -> list[list[str]]:
    """The stripped cells of each body row of the markdown table whose header row starts with `header` (the table
    may sit indented in a list item)."""
    table = text[text.index(header) :].split("\n\n")[0].splitlines()[2:]
    return [[cell.strip() for cell in row.strip().strip("|").split("|")] for row in table]


def _check_per_seed(shown: str, per_seed: dict, what: str) -> None:
    """Figures like "+12 / +8 / -19" against a report's {seed: value}, one per training seed in seed order."""
    values = [per_seed[seed] for seed in sorted(per_seed, key=int)]
    figures = shown.split(" / ")
    assert len(figures) == len(values), f"{what}: one figure per seed in {shown!r}"
    assert all(map(_rounds_to, figures, values)), f"{what}: {shown} against {values}"


def _check_against_plain(column: str, paired: str, by_seed: str, against: dict) -> None:
    """Cells like "34 / 49 (p = 0.12)" and "-35 / +10 / +10 (26.0; p = 0.77)" against a report's paired entry:
    episodes only OCI won / only plain won with the sign test's p, and OCI minus plain per training seed with
    their sd and the t-test's p over the seeds."""
    wins, losses, p = re.fullmatch(r"(\d+) / (\d+) \(p = ([\d.]+)\)", paired).groups()
    assert (int(wins), int(losses)) == (against["wins"], against["losses"]), f"{column}: paired"
    assert _rounds_to(p, against["p"]), f"{column}: the sign test's p"
    seeds, sd, seed_p = re.fullmatch(r"(.+) \(([\d.]+); p = ([\d.]+)\)", by_seed).groups()
    _check_per_seed(seeds, against["seeds"]["by_seed"], f"{column}: by seed")
    assert _rounds_to(sd, against["seeds"]["sd"]), f"{column}: by-seed sd"
    assert _rounds_to(seed_p, against["seeds"]["p"]), f"{column}: the t-test's p over the seeds"


def test_the_readme_s_oci_against_plain_table_rounds_from_the_committed_report():
    """The README's OCI-against-plain table is written by hand from the report's JSON: a figure copied from the
    wrong column, or left behind when the report is remade, fails here."""
    report = json.loads((RESULTS / "benchmark_standard.json").read_text())
    oci, plain = report["rows"]["oci[tiny]"]["columns"], report["rows"]["plain"]["columns"]
    readme = README.read_text()
    table = _table_rows(readme, "| column | OCI - plain |")
    assert sorted(row[0] for row in table) == sorted(oci), "one row per column of the report"
    for column, gap, paired, by_seed, sensitivity in table:
        assert _rounds_to(gap, oci[column]["mean"] - plain[column]["mean"]), f"{column}: OCI - plain"
        _check_against_plain(column, paired, by_seed, oci[column]["paired"]["plain"])
        layout, demos = column.split("/")
        cells = [
            c["positions"]["box_sensitivity"]
            for c in report["cells"]
            if (c["cell"]["variant"], c["cell"]["backend"], c["cell"]["layout"], c["cell"]["demos"])
            == ("oci", "tiny", layout, int(demos))
        ]
        low, high = sensitivity.split("-")
        assert _rounds_to(low, min(cells)) and _rounds_to(high, max(cells)), f"{column}: box sensitivity range"


# The 120-epoch probes' reports, one per column of the grid (examples/report_probes.py over six records each).
EPOCH_REPORTS = {
    "fixed/10": "probe_long_tasks_fixed5_e120_d10.json",
    "fixed/25": "probe_long_tasks_fixed5_e120.json",
    "moved/10": "probe_long_tasks_moved5_e120_d10.json",
    "moved/25": "probe_long_tasks_moved5_e120.json",
}


def _check_seeds_row(shown: str, column: dict) -> None:
    """A cell like "65.7 (69 / 64 / 64)": the row's mean over the seeds, then each seed's mean in seed order."""
    mean, seeds = re.fullmatch(r"([\d.]+) \((.+)\)", shown).groups()
    assert _rounds_to(mean, column["mean"]), f"mean {mean}"
    _check_per_seed(seeds, column["seed_means"], "seed means")


def test_the_readme_s_epochs_table_rounds_from_the_grid_and_the_120_epoch_reports():
    """The README's table of both stops is written by hand from the grid's report (60 epochs) and the four probe
    reports (120 epochs): a figure from the wrong column or stop, or left behind when a report is remade, fails."""
    grid = json.loads((RESULTS / "benchmark_standard.json").read_text())["rows"]
    readme = README.read_text()
    table = _table_rows(readme, "| column | plain, 60 epochs |")
    assert sorted(row[0] for row in table) == sorted(EPOCH_REPORTS), "one row per column"
    for column, plain60, oci60, plain120, oci120, gaps, by_seed, paired in table:
        long = json.loads((RESULTS / EPOCH_REPORTS[column]).read_text())["rows"]
        for shown, figures in (
            (plain60, grid["plain"]["columns"][column]),
            (oci60, grid["oci[tiny]"]["columns"][column]),
            (plain120, long["plain"]["columns"][column]),
            (oci120, long["oci[tiny]"]["columns"][column]),
        ):
            _check_seeds_row(shown, figures)
        gap60, gap120 = gaps.split(" / ")
        for shown, rows in ((gap60, grid), (gap120, long)):
            gap = rows["oci[tiny]"]["columns"][column]["mean"] - rows["plain"]["columns"][column]["mean"]
            assert _rounds_to(shown, gap), f"{column}: OCI - plain {shown} against {gap:.2f}"
        _check_against_plain(column, paired, by_seed, long["oci[tiny]"]["columns"][column]["paired"]["plain"])
