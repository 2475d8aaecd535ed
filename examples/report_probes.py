"""One report over `probe_long_tasks.py` cells that differ only in variant and training seed: the benchmark's
own tables (rows paired with plain on the same evaluation episodes, seeds pooled, per-task rates with box
sensitivity) and chart, for probes run in separate folders and sessions, e.g. the far layout's three seeds of
OCI and plain:

    .venv/bin/python examples/report_probes.py --out outputs/far5_report \\
        examples/results/probe_long_tasks/{oci,plain}_far5-seed{0,1,2}.json

Each record's own probe command (kept in it) gives its settings; records whose settings differ otherwise are
refused, since their rows would not compare. Writes OUT/results.{md,json,png}.
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import shutil
from dataclasses import replace
from pathlib import Path

from probe_long_tasks import parse_args as parse_probe_args
from probe_long_tasks import probe_budget

from lerobot_oci.benchmark import benchmark
from lerobot_oci.benchmark.budgets import Budget

PROBE_SCRIPT = "examples/probe_long_tasks.py"


def record_budget(path: Path, record: dict) -> Budget:
    """The budget a probe record was run under, read back from the probe command it keeps, narrowed to the
    record's own training seed (a command with several `--seed` values made one record each)."""
    argv = shlex.split(record.get("code", {}).get("command", ""))  # a cell record keeps its command under `code`
    if PROBE_SCRIPT not in argv:
        raise SystemExit(
            f"report_probes: {path} was not made by {PROBE_SCRIPT} (its command: {argv[:2]}); give probe records"
        )
    try:
        probe_args = parse_probe_args(argv[argv.index(PROBE_SCRIPT) + 1 :])
    except SystemExit:  # argparse has printed what it could not read; name the record that carries it
        raise SystemExit(
            f"report_probes: {path}'s probe command does not parse with today's {PROBE_SCRIPT} (argparse's message "
            "above); report it from a worktree of the commit the record names"
        ) from None
    return replace(probe_budget(probe_args), seeds=(record["cell"]["seed"],))


def merged_budget(budgets: dict[Path, Budget]) -> Budget:
    """One budget holding every record's variant and seed; any other difference between records is refused."""
    first_path, first = next(iter(budgets.items()))
    for path, budget in budgets.items():
        if replace(budget, variants=(), seeds=()) != replace(first, variants=(), seeds=()):
            raise SystemExit(f"report_probes: {path} was run with other settings than {first_path}; report them apart")
    # the report orders its rows and picks the rows it pairs against by name, so the order here does not matter
    variants = tuple(dict.fromkeys(v for b in budgets.values() for v in b.variants))
    return replace(first, variants=variants, seeds=tuple(sorted({s for b in budgets.values() for s in b.seeds})))


def report(records: dict[Path, dict], out: Path) -> None:
    """The benchmark's report of `records` (path: record) in `out`, under the budget they were run with."""
    budget = merged_budget({path: record_budget(path, record) for path, record in records.items()})
    cells = out / "cells"  # the runner reads finished cells by their keys
    cells.mkdir(parents=True, exist_ok=True)
    for path, record in records.items():
        if path.resolve() != (cells / f"{record['key']}.json").resolve():  # a record may be written there already
            shutil.copyfile(path, cells / f"{record['key']}.json")
    benchmark(budget, out, report_only=True, measure=False, cells=cells)


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="a folder of its own for the report")
    parser.add_argument("records", type=Path, nargs="+", help="probe cell records (OUT/cells/<cell>.json or copies)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s", force=True)
    report({path: json.loads(path.read_text()) for path in args.records}, args.out)
    print(f"report: {args.out / 'results.md'}")
    return args.out


if __name__ == "__main__":
    main()
