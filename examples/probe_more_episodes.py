"""More evaluation episodes for finished probe cells, to settle a comparison the first 20 per task leave open.

`lerobot-eval` starts a task's episode i from seed `eval_seed + i`, so evaluating a cell's checkpoint from the
seed after its last episode and appending the outcomes gives exactly the record a longer evaluation would
have given. This does that for each record given with `--extend` (its checkpoint must be on this machine), takes
the records given with `--keep` as they are (a seed whose checkpoint is gone), and writes the benchmark's report
of them all (`report_probes.py`): every row pooled over its records, paired with plain episode by episode (same
training seed, task and episode index; a longer record pairs only on the episodes both ran), per task and
overall, e.g. the far layout:

    .venv/bin/python examples/probe_more_episodes.py --out outputs/far5_more --episodes 60 \\
        --extend examples/results/probe_long_tasks/{oci,plain}_far5-seed{1,2}.json \\
        --keep examples/results/probe_long_tasks/{oci,plain}_far5-seed0.json
    # the same report from the committed extended records, on any machine (nothing is evaluated)
    .venv/bin/python examples/probe_more_episodes.py --out outputs/far5_report \\
        --keep examples/results/probe_more_episodes_far5/cells/*.json \\
        examples/results/probe_long_tasks/{oci,plain}_far5-seed0.json

Writes OUT/cells/<cell>.json (the extended records; a rerun skips those already extended) and the report,
OUT/results.{md,json,png}.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

from report_probes import record_budget, report
from tqdm import tqdm

from lerobot_oci.benchmark.cells import Cell, cell_record, command_flag, write_result
from lerobot_oci.benchmark.provenance import provenance
from lerobot_oci.benchmark.runner import CellFailed, check_held_out, evaluate_checkpoint

os.environ.setdefault("MUJOCO_GL", "egl")


def episodes_per_task(path: Path, record: dict) -> int:
    counts = {len(task["successes"]) for task in record["per_task"].values()}
    if len(counts) != 1:
        raise SystemExit(f"probe_more_episodes: {path} has tasks with different episode counts {sorted(counts)}")
    return counts.pop()


def training_data(record: dict) -> Path:
    """The dataset the cell trained on, from its `lerobot-train` command: its recording names the seeds to avoid."""
    root = command_flag(record, "train", "--dataset.root")
    if root is None:
        raise SystemExit(f"probe_more_episodes: {record['key']}'s training command names no --dataset.root")
    return Path(root)


def extended_path(out: Path, key: str) -> Path:
    """Where a cell's extended record lives: a rerun skips the cells that have one."""
    return out / "cells" / f"{key}.json"


def extend(path: Path, record: dict, episodes: int, out: Path) -> dict:
    """`record` with `episodes` more evaluation episodes per task, from the seed after its last one."""
    checkpoint = Path(record["checkpoint"])
    cell = Cell(**record["cell"])
    have = episodes_per_task(path, record)
    first_seed = record["eval_seed"] + have
    data = training_data(record)
    check_held_out(data, first_seed, episodes)
    budget = replace(record_budget(path, record), eval_episodes=episodes)
    more, seconds, command = evaluate_checkpoint(
        cell, budget, checkpoint, out / "runs" / cell.key, "cpu", threads=1, first_seed=first_seed
    )
    if more.keys() != record["per_task"].keys():
        raise SystemExit(f"probe_more_episodes: {cell.key} evaluated tasks {sorted(more)}, its record holds others")
    per_task = {task: record["per_task"][task]["successes"] + more[task] for task in more}
    # everything else of the record (its training, commands, code) stays; what cell_record derives is made anew
    derived = ("key", "cell", "per_task", "success_rate", "n_episodes", "eval_seed")
    kept = {name: value for name, value in record.items() if name not in derived}
    extended = cell_record(cell, per_task, eval_seed=record["eval_seed"], **kept)
    extended["more_episodes"] = {"first_seed": first_seed, "episodes": episodes, "seconds": seconds}
    extended["more_episodes"]["command"] = " ".join(command)
    extended["more_episodes"]["evaluated_by"] = provenance()
    write_result(extended_path(out, cell.key), extended)
    return extended


def check_checkpoint_here(path: Path, record: dict, script: str, remedy: str = "") -> None:
    """Refuse a record whose checkpoint is not on this machine (only the record landed): `remedy` comes before
    retraining in what to do."""
    if not (Path(record["checkpoint"]) / "config.json").is_file():
        raise SystemExit(
            f"{script}: {path}'s checkpoint {record['checkpoint']} is not on this machine; {remedy}train the cell "
            "again with probe_long_tasks.py"
        )


def check_extendable(path: Path, record: dict, episodes: int, out: Path) -> None:
    """Refuse, before anything runs, a record whose checkpoint or data is not here, or one already extended
    by another count."""
    check_checkpoint_here(path, record, "probe_more_episodes", "give it with --keep, or ")
    if not training_data(record).is_dir():
        raise SystemExit(f"probe_more_episodes: {path}'s training data {training_data(record)} is not on this machine")
    done = extended_path(out, record["key"])
    if done.exists():
        wanted = episodes_per_task(path, record) + episodes
        if (got := episodes_per_task(done, json.loads(done.read_text()))) != wanted:
            raise SystemExit(
                f"probe_more_episodes: {done} holds {got} episodes per task, not {wanted}; use another --out"
            )


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=60, help="more episodes per task for each --extend record")
    parser.add_argument("--extend", type=Path, nargs="+", default=[], help="probe records to evaluate further")
    parser.add_argument("--keep", type=Path, nargs="*", default=[], help="probe records to report as they are")
    parser.add_argument("--workers", type=int, default=2, help="evaluations at once (one thread each)")
    args = parser.parse_args(argv)
    if not args.extend and not args.keep:
        parser.error("give the records to report: --extend (to evaluate further) and / or --keep")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s", force=True)
    to_extend = {path: json.loads(path.read_text()) for path in args.extend}
    for path, record in to_extend.items():
        check_extendable(path, record, args.episodes, args.out)
    todo = {p: r for p, r in to_extend.items() if not extended_path(args.out, r["key"]).exists()}
    failed = []
    with ThreadPoolExecutor(args.workers) as pool, tqdm(total=len(todo), desc="evaluations", unit="cell") as bar:
        jobs = {
            pool.submit(extend, path, record, args.episodes, args.out): record["key"] for path, record in todo.items()
        }
        for job, key in jobs.items():
            try:
                bar.set_postfix_str(f"{key}: {job.result()['success_rate']:.0%}")
            except CellFailed as error:  # the others go on; their records are kept for the rerun
                failed.append(f"{key}: {str(error).splitlines()[0]}")
            bar.update()
    if failed:
        raise SystemExit(
            f"probe_more_episodes: {len(failed)} evaluation(s) failed (a rerun evaluates only those):\n"
            + "\n".join(failed)
        )
    extended = [extended_path(args.out, r["key"]) for r in to_extend.values()]
    report({path: json.loads(path.read_text()) for path in [*extended, *args.keep]}, args.out)
    print((args.out / "results.md").read_text())
    return args.out


if __name__ == "__main__":
    main()
