"""`lerobot-oci benchmark`: the paper's Kitchen experiments with LeRobot's own train and eval loops.

    lerobot-oci benchmark --budget quick --out outputs/benchmark_quick      # 2 CPU cores, < 1 hour, noisy
    lerobot-oci benchmark --budget full --out outputs/benchmark_full --workers 4 [--shard 0/2] [--device cuda]
    lerobot-oci benchmark --budget standard --out outputs/benchmark_standard --rows 'oci_lean[tiny]'  # one row

Each finished cell is saved in OUT/cells/ at once; a rerun skips it. The report (OUT/results.{md,png,json})
is rewritten from every finished cell at the end of a run, or alone with --report-only.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import MISSING, asdict, fields
from pathlib import Path

from lerobot_oci.benchmark.budgets import BUDGETS, Budget
from lerobot_oci.benchmark.cells import Cell, evaluated_as_now, write_result
from lerobot_oci.benchmark.performance import PERFORMANCE_FILE, performance_report
from lerobot_oci.benchmark.provenance import provenance
from lerobot_oci.benchmark.report import write_report
from lerobot_oci.benchmark.runner import (
    BACKENDS_FILE,
    BIN,
    DEFAULT_CHECKPOINT_EVERY,
    Layout,
    plan,
    run_benchmark,
    unknown_rows,
)

BUDGET_FILE = "budget.json"
WRITTEN_BY = "written_by"


def _shard(text: str) -> tuple[int, int]:
    index, count = (int(part) for part in text.split("/"))
    if not 0 <= index < count:
        raise argparse.ArgumentTypeError(f"--shard wants i/n with 0 <= i < n, got {text!r}")
    return index, count


def _model_pair(text: str) -> tuple[str, str]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--mllm-model wants backend=model, got {text!r}")
    backend, model = text.split("=", 1)
    return backend, model


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--budget", choices=sorted(BUDGETS), default="quick")
    parser.add_argument("--out", type=Path, required=True, help="folder for datasets, runs, cells and the report")
    parser.add_argument("--workers", type=int, default=1, help="cells trained and evaluated in parallel")
    parser.add_argument("--shard", type=_shard, default=(0, 1), help="run only cells i, i+n, ... (i/n)")
    parser.add_argument(
        "--rows", nargs="+", default=(), metavar="ROW", help="run only these rows' cells, e.g. 'oci_lean[tiny]'"
    )
    parser.add_argument("--device", default="cpu", help="the policies' device (cpu, cuda)")
    parser.add_argument(
        "--mllm-model", type=_model_pair, action="append", default=[], help="backend=model (Hub id or folder)"
    )
    parser.add_argument("--report-only", action="store_true", help="rewrite the report from the finished cells")
    parser.add_argument(
        "--cells", type=Path, default=None, help="folder for the finished cells' records (default OUT/cells)"
    )
    parser.add_argument(
        "--checkpoint-every",
        type=int,
        default=DEFAULT_CHECKPOINT_EVERY,
        help="training steps between the checkpoints an interrupted cell resumes from",
    )


GRID = ("layouts", "views", "demos", "seeds", "variants", "backends", "only")
"""Budget fields that only add or drop cells: a folder's budget may grow along these; every other field
changes how each cell is trained or evaluated."""


def check_budget(folder: Path, budget: Budget) -> None:
    """A folder of cells holds one budget: cells trained or evaluated another way must not be mixed into its
    tables. The grid may grow (another variant, more seeds); the folder then records the new grid, with the
    commit and command that wrote it (`written_by`)."""
    path = folder / BUDGET_FILE
    wanted = json.loads(json.dumps(asdict(budget)))
    found = json.loads(path.read_text()) if path.exists() else {}
    # A setting added to Budget after the folder was written is read there at its default: the cells were run so.
    defaults = json.loads(json.dumps({f.name: f.default for f in fields(Budget) if f.default is not MISSING}))
    held = {**defaults, **{key: value for key, value in found.items() if key != WRITTEN_BY}} if found else wanted
    changed = sorted(k for k in wanted if held.get(k) != wanted[k] and k not in GRID)
    if changed:
        raise ValueError(
            f"{folder} holds a benchmark run with other settings ({', '.join(changed)}); use another --out"
        )
    if held != wanted or WRITTEN_BY not in found:
        folder.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({**wanted, WRITTEN_BY: provenance()}, indent=1))


def finished(budget: Budget, out: Path, cells: Path | None = None) -> list[dict]:
    """The records the tables may show: finished cells evaluated on today's seeds (others are logged)."""
    layout = Layout(out, cells)
    records = [json.loads(layout.result(c).read_text()) for c in plan(budget) if layout.result(c).exists()]
    stale = [r["key"] for r in records if not evaluated_as_now(r)]
    if stale:
        logging.warning("left out of the report, evaluated on other seeds (a run evaluates them again): %s", stale)
    return [r for r in records if evaluated_as_now(r)]


def report(budget: Budget, out: Path, records: list[dict], failed: list[str], performance: dict | None) -> dict:
    cells: list[Cell] = plan(budget)
    backends = json.loads((out / BACKENDS_FILE).read_text()) if (out / BACKENDS_FILE).exists() else {}
    skipped = {
        c.key: backends[c.backend]["unavailable"]
        for c in cells
        if c.backend in backends and backends[c.backend]["unavailable"]
    }
    return write_report(budget, out, records, skipped, failed, performance)


def benchmark(
    budget: Budget, out: Path, report_only: bool = False, measure: bool = True, cells: Path | None = None, **options
) -> dict:
    """Run (or resume) the budget's cells, measure the run-time costs on their checkpoints (`measure`), and
    write the report; raises if a cell failed, after reporting the others."""
    check_budget(out, budget)
    if cells is not None:
        check_budget(cells, budget)
    failed = [] if report_only else run_benchmark(budget, out, cells=cells, **options)
    records = finished(budget, out, cells)
    performance_path = out / PERFORMANCE_FILE
    if measure and not report_only:
        write_result(performance_path, performance_report(budget, records, out, BIN))
    performance = json.loads(performance_path.read_text()) if performance_path.exists() else None
    result = report(budget, out, records, failed, performance)
    logging.info("report: %s", out / "results.md")
    if failed:
        raise RuntimeError(f"{len(failed)} cell(s) failed (see their logs under {out / 'runs'}): {failed}")
    return result


def run(args: argparse.Namespace) -> int:
    if (error := unknown_rows(BUDGETS[args.budget], tuple(args.rows))) is not None:
        print(f"lerobot-oci benchmark: error: {error}", file=sys.stderr)
        return 2
    benchmark(
        BUDGETS[args.budget],
        args.out,
        report_only=args.report_only,
        workers=args.workers,
        shard=args.shard,
        rows=tuple(args.rows),
        device=args.device,
        models=dict(args.mllm_model),
        cells=args.cells,
        checkpoint_every=args.checkpoint_every,
    )
    print((args.out / "results.md").read_text())
    return 0
