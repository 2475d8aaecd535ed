"""Does an evaluation episode fail more often the farther the kitchen stands from where it stood on average?

A policy that ignores where the kitchen is acts as if it stood at its training recording's mean offset, so its
success should fall with the distance of an episode's offset from that mean; a policy that reads the boxes
should hold up. This probe asks the benchmark's finished cells of one column that question: it draws each
evaluation episode's kitchen offset by resetting the Kitchen env with the episode's seed (`lerobot-eval` gives
episode i of every task the seed `eval_seed + i`), splits the episodes at the median distance from the training
mean, and prints each row's success on the nearer and the farther half, pooled over tasks and training seeds,
with the paired count against `--reference` in each half. `--png` draws success against distance, by quarter.

    .venv/bin/python examples/probe_offset_success.py --out outputs/benchmark_standard \
        --cells examples/results/benchmark_standard_cells --column moved/25
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from lerobot_oci.annotations import AnnotationStore
from lerobot_oci.benchmark.budgets import BUDGETS, LAYOUT_NOISE
from lerobot_oci.benchmark.cells import Cell, training_episodes
from lerobot_oci.benchmark.command import finished
from lerobot_oci.benchmark.paired import episode_outcomes, sign_test, wins_and_losses
from lerobot_oci.benchmark.provenance import provenance
from lerobot_oci.benchmark.report import summarise
from lerobot_oci.benchmark.runner import Layout
from lerobot_oci.data.record_kitchen import recorded_episodes
from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv
from lerobot_oci.envs.kitchen.tasks import TASKS
from lerobot_oci.mllm import MLLMConfig, make_backend

QUARTERS = 4


def evaluation_starts(task: str, layout_noise: float, first_seed: int, episodes: int, image_size: int) -> list:
    """Each of a task's evaluation episodes' kitchen (x, y) offset, metres, and first left-view frame, as the env
    draws them."""
    env = FrankaKitchenEnv(task=task, camera_views="left", image_size=image_size, layout_noise=layout_noise)
    try:
        starts = []
        for episode in range(episodes):
            observation, _ = env.reset(seed=first_seed + episode)
            starts.append((env.kitchen_offset[:2].copy(), observation["pixels"]))
        return starts
    finally:
        env.close()


def direction_words(augmented) -> tuple[str, ...]:
    return tuple(grounded.direction for grounded in augmented.objects)


def trained_episodes(layout: Layout, cell: Cell) -> dict[int, dict]:
    """The recording's own report of each episode the cell trained on (task, instruction, kitchen offset)."""
    try:
        episodes = recorded_episodes(layout.data(cell.layout, cell.view))
    except FileNotFoundError as error:
        raise SystemExit(f"{error}; give --out the benchmark folder that recorded the column's data") from None
    return {e: episodes[e] for e in training_episodes(cell, BUDGETS["standard"])}


def words_changed(starts: list, task: str, trained: dict[int, dict], store: AnnotationStore, backend) -> list[bool]:
    """Per evaluation start, whether the MLLM's direction words for the task's objects differ from every word
    set it gave the training episodes (`trained`, annotated in `store`) of that task: an instruction the policy
    never trained on."""
    seen = {
        direction_words(store.get(e, record["instruction"])) for e, record in trained.items() if record["task"] == task
    }
    instruction = TASKS[task].instruction
    return [direction_words(backend.augment(frames, instruction)) not in seen for _, frames in starts]


def success_where(outcomes: dict, chosen) -> tuple[float, float, int]:
    """Success % over the episodes `chosen(task, index)` keeps, its binomial standard error, and their number
    (`outcomes` keyed as `paired.episode_outcomes` keys them: view, seed, evaluation seed, task, index)."""
    per_seed: dict[int, list[bool]] = {}
    for (_, seed, _, task, index), success in outcomes.items():
        if chosen(task, index):
            per_seed.setdefault(seed, []).append(success)
    figures = summarise(per_seed)
    return figures["mean"], figures["se"], figures["n_episodes"]


def paired_where(outcomes: dict, reference: dict, chosen) -> tuple[int, int, float]:
    """Episodes only the row won / only the reference won, among those both ran that `chosen` keeps."""
    wins, losses = wins_and_losses(outcomes, reference, [e for e in outcomes if e in reference and chosen(*e[3:])])
    return wins, losses, sign_test(wins, losses)


def draw(by_quarter: dict[str, list[tuple[float, float, int]]], edges_cm: np.ndarray, column: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    centres = (edges_cm[:-1] + edges_cm[1:]) / 2
    for row, figures in by_quarter.items():
        episodes = sum(n for _, _, n in figures)
        ax.plot(centres, [success for success, _, _ in figures], marker="o", label=f"{row} ({episodes} episodes)")
    ax.set_xlabel("distance of the episode's kitchen offset from the training mean (cm), by quarter")
    ax.set_ylabel("success %")
    ax.set_title(f"{column}: success against how far the kitchen stands from its mean")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="the benchmark folder that recorded the data")
    parser.add_argument("--cells", type=Path, default=None, help="the finished cells' records (default OUT/cells)")
    parser.add_argument("--column", default="moved/25", help="layout/demos")
    parser.add_argument("--reference", default="plain", help="the row the others are paired against")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    parser.add_argument("--png", type=Path, default=None, help="draw success against distance here")
    parser.add_argument("--words", default=None, help="an MLLM backend (tiny): count starts with new direction words")
    args = parser.parse_args()
    records = [
        r for r in finished(BUDGETS["standard"], args.out, args.cells) if Cell(**r["cell"]).column == args.column
    ]
    if not records:
        raise SystemExit(f"{args.cells or args.out / 'cells'}: no finished cell in column {args.column}")
    cell = Cell(**records[0]["cell"])
    if LAYOUT_NOISE[cell.layout] == 0:
        raise SystemExit(f"column {args.column}: the kitchen does not move in the {cell.layout} layout")
    first_seed, tasks = records[0]["eval_seed"], list(records[0]["per_task"])
    episodes = len(records[0]["per_task"][tasks[0]]["successes"])
    for record in records:  # each task's outcome i is matched with the i-th start below
        for task, figures in record["per_task"].items():
            if len(figures["successes"]) != episodes:
                raise SystemExit(
                    f"{record['key']}: {task} has {len(figures['successes'])} evaluation episodes, not {episodes}"
                )
    layout = Layout(args.out, args.cells)
    trained = trained_episodes(layout, cell)
    centre = np.mean([e["kitchen_offset"][:2] for e in trained.values()], axis=0)
    budget = BUDGETS["standard"]
    starts = {
        t: evaluation_starts(t, LAYOUT_NOISE[cell.layout], first_seed, episodes, budget.image_size) for t in tasks
    }
    distances = {t: 100 * np.linalg.norm([offset for offset, _ in s] - centre, axis=1) for t, s in starts.items()}
    pooled = np.concatenate(list(distances.values()))
    median, edges = float(np.median(pooled)), np.quantile(pooled, np.linspace(0, 1, QUARTERS + 1))
    # Quarter q holds the distances in [edges[q], edges[q + 1]); the largest falls in the last.
    quarter = {t: np.minimum(np.searchsorted(edges, d, side="right") - 1, QUARTERS - 1) for t, d in distances.items()}
    halves = {"near": lambda t, i: distances[t][i] <= median, "far": lambda t, i: distances[t][i] > median}
    rows = {row: columns[args.column] for row, columns in episode_outcomes(records).items()}
    print(
        f"{args.column}: {episodes} evaluation starts per task, the kitchen {pooled.min():.1f}-{pooled.max():.1f} cm "
        f"from its training mean, median {median:.1f} cm\n"
    )
    print(f"| row | episodes | near half | far half | far - near | paired against {args.reference}: near / far |")
    print("|---|---|---|---|---|---|")
    result = {}
    for row, outcomes in rows.items():
        split = {half: success_where(outcomes, chosen) for half, chosen in halves.items()}
        pairs = {}
        if row != args.reference and args.reference in rows:
            pairs = {half: paired_where(outcomes, rows[args.reference], chosen) for half, chosen in halves.items()}
        paired_text = "; ".join(f"{w} / {lost} (p = {p:.2f})" for w, lost, p in pairs.values()) or "–"
        (near, near_se, _), (far, far_se, _) = split["near"], split["far"]
        print(
            f"| {row} | {len(outcomes)} | {near:.1f} ± {near_se:.1f} | {far:.1f} ± {far_se:.1f} | {far - near:+.1f} "
            f"| {paired_text} |"
        )
        quarters = [success_where(outcomes, lambda t, i, q=q: quarter[t][i] == q) for q in range(QUARTERS)]
        result[row] = {"episodes": len(outcomes), "halves": split, "paired": pairs, "quarters": quarters}
    words = {}
    if args.words:
        backend = make_backend(MLLMConfig(backend=args.words))
        store = AnnotationStore.load(layout.data(cell.layout, cell.view), backend.config)
        changed = {t: words_changed(starts[t], t, trained, store, backend) for t in tasks}
        for half, chosen in halves.items():
            words[half] = sum(changed[t][i] for t in tasks for i in range(episodes) if chosen(t, i))
        words["farthest_quarter"] = sum(
            changed[t][i] for t in tasks for i in range(episodes) if quarter[t][i] == QUARTERS - 1
        )
        words["per_task"] = {t: int(sum(c)) for t, c in changed.items()}
        print(f"\nevaluation starts whose '{args.words}' direction words no training episode of the task had: {words}")
    if args.png:
        draw({row: figures["quarters"] for row, figures in result.items()}, edges, args.column, args.png)
    if args.json:
        summary = {"column": args.column, "median_cm": median, "quarter_edges_cm": edges.tolist(), "rows": result}
        summary["starts_with_unseen_words"] = words
        args.json.write_text(json.dumps({**provenance(), **summary}, indent=1))


if __name__ == "__main__":
    main()
