"""Success over the epochs of one training run: a probe cell's numbered checkpoints evaluated as its record is.

Twice the epochs took plain up and OCI down (README, "The steps rule"), each measured at two checkpoints of a
run. Two points cannot tell a trend from the spread between neighbouring checkpoints, so this evaluates more of
them: each `--steps` checkpoint of every cell in a `probe_long_tasks.py` folder, with the cell's own
`lerobot-eval` command (same tasks, layout and evaluation seeds, so the points pair episode by episode). The
runner deletes the numbered checkpoints once a cell's training ends (an OCI cell's are 160 MB each), so run
this while it trains, on the checkpoints written so far, e.g.

    .venv/bin/python examples/probe_checkpoint_curve.py --out outputs/probe_long_tasks/oci_fixed5_e120_s1 \\
        --steps 2500 5000 7500

Writes OUT/curve/<cell>-step<N>.json (cell records with `steps` and `epochs`; a rerun skips those written) and
OUT/curve/<cell>.{md,png}: each task's success and the mean at every evaluated step, with the cell's finished
record (OUT/cells/<cell>.json) as the last point where it exists. `pair_records.py` pairs any two points.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import fields
from pathlib import Path

from tqdm import tqdm

from lerobot_oci.benchmark.budgets import Budget
from lerobot_oci.benchmark.cells import cell_record, training_episodes, write_result
from lerobot_oci.benchmark.command import BUDGET_FILE
from lerobot_oci.benchmark.provenance import provenance
from lerobot_oci.benchmark.runner import Layout, evaluate_checkpoint, frames_in, plan


def _tuples(value):
    return tuple(_tuples(item) for item in value) if isinstance(value, list) else value


def read_budget(out: Path) -> Budget:
    """The budget a benchmark folder was run under, from the `budget.json` the runner wrote there."""
    path = out / BUDGET_FILE
    if not path.is_file():
        raise SystemExit(f"probe_checkpoint_curve: no {BUDGET_FILE} in {out}; give a probe_long_tasks.py --out folder")
    held = json.loads(path.read_text())
    return Budget(**{f.name: _tuples(held[f.name]) for f in fields(Budget) if f.name in held})


def numbered_checkpoint(run: Path, step: int) -> Path:
    checkpoint = run / "train" / "checkpoints" / f"{step:06d}" / "pretrained_model"
    if not (checkpoint / "model.safetensors").is_file():
        raise SystemExit(
            f"probe_checkpoint_curve: no checkpoint at step {step} in {run}; the runner keeps only the last once "
            "training ends, so evaluate the numbered ones while it trains (steps that are multiples of --save_freq)"
        )
    return checkpoint


def epochs_at(step: int, budget: Budget, frames: int) -> float:
    """How many passes over the cell's `frames` training frames `step` batches make."""
    return round(step * budget.batch_size / frames, 1)


def evaluate_step(layout: Layout, budget: Budget, cell, step: int, frames: int) -> dict:
    """The cell's `lerobot-eval` on its checkpoint at `step`, as a cell record with the step and its epochs."""
    checkpoint = numbered_checkpoint(layout.run(cell), step)
    output = layout.out / "curve" / "runs" / f"{cell.key}-step{step}"
    per_task, seconds, command = evaluate_checkpoint(cell, budget, checkpoint, output, "cpu", threads=1)
    return cell_record(
        cell,
        per_task,
        steps=step,
        epochs=epochs_at(step, budget, frames),
        eval_seconds=seconds,
        commands={"eval": " ".join(command)},
        checkpoint=str(checkpoint),
        code=provenance(),
    )


def curve_table(points: list[dict]) -> str:
    """Markdown: a row per evaluated step, each task's success (%) and the mean."""
    tasks = list(points[0]["per_task"])
    lines = [f"| step | epochs | {' | '.join(tasks)} | mean |", "|---" * (len(tasks) + 3) + "|"]
    for point in points:
        shown = " | ".join(f"{100 * point['per_task'][task]['success_rate']:.0f}" for task in tasks)
        lines.append(f"| {point['steps']} | {point['epochs']:.0f} | {shown} | {100 * point['success_rate']:.1f} |")
    return "\n".join(lines)


def curve_chart(points: list[dict], title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [point["epochs"] for point in points]
    figure, axes = plt.subplots(figsize=(8, 4))
    for task in points[0]["per_task"]:
        rates = [100 * point["per_task"][task]["success_rate"] for point in points]
        axes.plot(epochs, rates, marker="o", linewidth=1, alpha=0.7, label=task)
    axes.plot(epochs, [100 * point["success_rate"] for point in points], "k-o", linewidth=2.5, label="mean")
    axes.set(xlabel="epochs", ylabel="success (%)", ylim=(-5, 105), title=title)
    axes.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.02, 0.5))  # beside the lines, not over them
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def main(argv: list[str] | None = None) -> dict[str, list[dict]]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="a probe_long_tasks.py --out folder")
    parser.add_argument("--steps", type=int, nargs="+", required=True, help="the checkpoints' training steps")
    args = parser.parse_args(argv)
    budget, layout = read_budget(args.out), Layout(args.out)
    curves = {}
    for cell in plan(budget):
        frames = frames_in(layout.data(cell.layout, cell.view), training_episodes(cell, budget))
        points = []
        for step in tqdm(sorted(args.steps), desc=f"{cell.key} checkpoints", unit="checkpoint"):
            path = args.out / "curve" / f"{cell.key}-step{step}.json"
            if not path.exists():  # a rerun skips the steps it has
                write_result(path, evaluate_step(layout, budget, cell, step, frames))
            points.append(json.loads(path.read_text()))
        if layout.result(cell).exists():  # the finished cell: the run's last checkpoint
            final = json.loads(layout.result(cell).read_text())
            points.append({**final, "epochs": epochs_at(final["steps"], budget, frames)})
        table = curve_table(points)
        print(table)
        (args.out / "curve" / f"{cell.key}.md").write_text(f"# {cell.key}: success over the epochs\n\n{table}\n")
        curve_chart(points, f"{cell.key}: success over the epochs", args.out / "curve" / f"{cell.key}.png")
        curves[cell.key] = points
    return curves


if __name__ == "__main__":
    main()
