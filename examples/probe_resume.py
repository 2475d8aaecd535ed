"""Whether a resumed training run is the run it interrupted, and whether a run repeats at all.

A grid cell resumed from step 1000 scored 32 points below the same seed's uninterrupted run (README, "A cell
moves with its training run"). This runs a probe cell's own `lerobot-train` command three times for a few
steps, from the `budget.json` and data of a `probe_long_tasks.py` folder:

- `straight` and `again`: to the end, uninterrupted (is CPU training repeatable bit for bit?);
- `resumed`: killed once its checkpoint at `--resume-at` is written, then trained on with LeRobot's
  `--resume=true`, as the runner resumes an interrupted cell (is the resume exact?).

    .venv/bin/python examples/probe_resume.py --cells outputs/probe_long_tasks/oci_fixed5_e120_s1 \\
        --out outputs/probe_resume/dropout01
    # the same with the policy's dropout off
    .venv/bin/python examples/probe_resume.py --cells outputs/probe_long_tasks/oci_fixed5_e120_s1 \\
        --out outputs/probe_resume/dropout0 --train-flag=--policy.dropout=0.0

Prints and writes OUT/resume.json: the largest difference of any weight between `straight` and each of the
others after the last step, and their logged losses.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import time
from dataclasses import replace
from pathlib import Path

from probe_checkpoint_curve import read_budget
from safetensors.torch import load_file

from lerobot_oci.benchmark.cells import LOGGED_LOSS, train_command
from lerobot_oci.benchmark.provenance import provenance
from lerobot_oci.benchmark.resume import checkpoints_in, last_model
from lerobot_oci.benchmark.runner import CellFailed, Layout, plan, run_logged, start_logged


def interrupted_at(command: list[str], run: Path, step: int, log: Path, threads: int) -> None:
    """Start `command` and kill it as soon as LeRobot points `last` at the checkpoint of `step`."""
    training = start_logged(command, log, threads)
    last = checkpoints_in(run) / "last"
    while not (last.exists() and last.resolve().name == f"{step:06d}"):
        if training.poll() is not None:
            raise CellFailed(f"probe_resume: the run ended before its checkpoint at step {step} ({log})")
        time.sleep(0.2)
    training.kill()
    training.wait()
    if last.resolve().name != f"{step:06d}":  # a later checkpoint slipped in before the kill
        raise CellFailed(f"probe_resume: the run passed step {step} before it was stopped; give a later --resume-at")


def largest_difference(first: Path, second: Path) -> float:
    """The largest absolute difference between any two corresponding weights of two `model.safetensors`."""
    a, b = load_file(first), load_file(second)
    return max((a[name].float() - b[name].float()).abs().max().item() for name in a)


def logged_losses(log: Path) -> dict[str, float]:
    """`lerobot-train`'s logged loss by step, from its log (progress bars' carriage returns split lines)."""
    text = log.read_text(errors="replace").replace("\r", "\n")
    return {step: float(loss) for step, loss in re.findall(rf"step:(\S+) .*?{LOGGED_LOSS}", text)}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cells", type=Path, required=True, help="a probe_long_tasks.py --out folder (its data)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--resume-at", type=int, default=20)
    parser.add_argument("--train-flag", action="append", default=[], help="a lerobot-train flag added to the cell's")
    parser.add_argument("--threads", type=int, default=1, help="each run's CPU threads (the runner gives a cell 2)")
    args = parser.parse_args(argv)
    if not 0 < args.resume_at < args.steps:
        parser.error(f"--resume-at must lie between 0 and --steps ({args.steps}), not {args.resume_at}")
    budget = read_budget(args.cells)
    budget = replace(budget, train_flags=(*budget.train_flags, *args.train_flag))
    cell = plan(budget)[0]
    data = Layout(args.cells).data(cell.layout, cell.view)
    runs = ("straight", "again", "resumed")
    for name in runs:  # an earlier attempt's: LeRobot refuses an output folder that exists
        shutil.rmtree(args.out / name, ignore_errors=True)
    args.out.mkdir(parents=True, exist_ok=True)

    def command(name: str) -> list[str]:
        output = args.out / name / "train"  # the runner's layout, where `last_model` looks
        return train_command(cell, budget, data, output, "cpu", args.steps, checkpoint_every=args.resume_at)

    for name in ("straight", "again"):
        run_logged(command(name), args.out / f"{name}.log", args.threads)
    first_log = args.out / "resumed-first.log"
    interrupted_at(command("resumed"), args.out / "resumed", args.resume_at, first_log, args.threads)
    config = last_model(args.out / "resumed") / "train_config.json"
    run_logged(["lerobot-train", f"--config_path={config}", "--resume=true"], args.out / "resumed.log", args.threads)

    weights = {name: last_model(args.out / name) / "model.safetensors" for name in runs}
    result = {
        "cell": cell.key,
        "steps": args.steps,
        "resume_at": args.resume_at,
        "train_flags": list(budget.train_flags),
        "threads": args.threads,
        "largest_weight_difference": {
            name: largest_difference(weights["straight"], weights[name]) for name in ("again", "resumed")
        },
        "losses": {
            name: logged_losses(args.out / f"{name}.log") for name in ("straight", "again", "resumed-first", "resumed")
        },
        "code": provenance(),
    }
    (args.out / "resume.json").write_text(json.dumps(result, indent=1))
    for name, difference in result["largest_weight_difference"].items():
        print(f"straight vs {name} after {args.steps} steps: largest weight difference {difference:.3g}")
    return result


if __name__ == "__main__":
    main()
