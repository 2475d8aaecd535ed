"""Turn finished cells into the paper's tables (markdown), a per-task, per-view bar chart like its Fig. 4
(PNG) and one JSON file with every number, the commands, versions, seeds and the commit."""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import asdict
from pathlib import Path

from lerobot_oci.benchmark.budgets import Budget
from lerobot_oci.benchmark.cells import EVAL_SEED, Cell
from lerobot_oci.benchmark.paired import REFERENCES, paired
from lerobot_oci.benchmark.provenance import provenance
from lerobot_oci.benchmark.variants import VARIANTS

PAPER = {  # Franka Kitchen, 5 tasks x 2 views, success % with (10, 25) demonstrations (paper Tables I, II)
    "oci": (61.7, 69.4),
    "oci_no_abs": (54.2, 63.5),
    "oci_no_rel": (49.6, 57.3),
    "oci_no_fr": (53.9, 62.3),
}
TABLES = {"paper": "Table I: methods", "ablation": "Table II: ablations", "beyond": "Beyond the paper"}


def summarise(per_seed: dict[int, list[bool]]) -> dict:
    """Mean success (%), its binomial standard error over the episodes of every seed pooled, and the spread over
    seeds."""
    successes = [s for episodes in per_seed.values() for s in episodes]
    n = len(successes)
    p = sum(successes) / n
    seed_means = [100 * sum(s) / len(s) for s in per_seed.values()]
    spread = (
        math.sqrt(sum((m - 100 * p) ** 2 for m in seed_means) / (len(seed_means) - 1)) if len(seed_means) > 1 else None
    )
    return {
        "mean": 100 * p,
        "se": 100 * math.sqrt(p * (1 - p) / n),
        "n_episodes": n,
        "seeds": sorted(per_seed),
        "seed_std": spread,
        "seed_means": {seed: 100 * sum(s) / len(s) for seed, s in sorted(per_seed.items())},
    }


def aggregate(records: list[dict]) -> dict:
    """rows[row][column] and per-task figures, where a column is (layout, demos) pooled over views and seeds,
    and per_view[row][(layout, demos, view)][task] feeds the chart."""
    # every figure keeps its episodes by training seed, so its seeds and seed spread are the cells' own
    seeds: dict = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
    per_task: dict = defaultdict(lambda: defaultdict(lambda: defaultdict(lambda: defaultdict(list))))
    per_view: dict = defaultdict(lambda: defaultdict(lambda: defaultdict(lambda: defaultdict(list))))
    sensitivity: dict = defaultdict(lambda: defaultdict(list))
    for record in records:
        cell = record["cell"]
        parsed = Cell(**cell)
        row, column, seed = parsed.row, parsed.column, parsed.seed
        if record.get("positions"):
            sensitivity[row][column].append(record["positions"]["box_sensitivity"])
        for task, result in record["per_task"].items():
            seeds[row][column][seed] += result["successes"]
            per_task[row][column][task][seed] += result["successes"]
            per_view[row][f"{column}/{cell['view']}"][task][seed] += result["successes"]
    pairs = paired(records)
    rows = {}
    for row, columns in seeds.items():
        rows[row] = {
            "columns": {
                c: summarise(by_seed)
                | _mean_sensitivity(sensitivity[row][c])
                | ({"paired": pairs[row][c]} if pairs[row][c] else {})
                for c, by_seed in columns.items()
            },
            "per_task": {c: {t: summarise(s) for t, s in tasks.items()} for c, tasks in per_task[row].items()},
            "per_view": {c: {t: summarise(s) for t, s in tasks.items()} for c, tasks in per_view[row].items()},
        }
    return rows


def _mean_sensitivity(values: list[float]) -> dict:
    """The mean box sensitivity of a row's cells in one column (see `sensitivity.py`), when measured."""
    return {"box_sensitivity": sum(values) / len(values)} if values else {}


def _variant(row: str) -> str:
    return row.split("[", 1)[0]


def _in_variant_order(rows) -> list[str]:
    """Rows as every table and the chart list them: by variant as `VARIANTS` lists them, then by backend."""
    return sorted(rows, key=lambda r: (list(VARIANTS).index(_variant(r)), r))


def _label(row: str) -> str:
    backend = row[len(_variant(row)) :].strip("[]")
    return VARIANTS[_variant(row)].label + (f" (`{backend}`)" if backend else "")


def _columns(budget: Budget) -> list[str]:
    return [f"{layout}/{demos}" for layout in budget.layouts for demos in budget.demos]


def _training(budget: Budget) -> str:
    return f"{budget.steps} training steps" if budget.steps else f"{budget.epochs:g} training epochs"


def _success(figures: dict | None, seeds: tuple[int, ...]) -> str:
    """Mean ± standard error, with the seeds' spread once every seed of the budget has run, else which have."""
    if figures is None:
        return "–"
    if len(figures["seeds"]) < len(seeds):
        spread = f" (seeds so far: {', '.join(map(str, figures['seeds']))})"
    else:
        spread = f" (sd {figures['seed_std']:.1f})" if figures["seed_std"] is not None else ""
    return f"{figures['mean']:.1f} ± {figures['se']:.1f}{spread}"


def _p_value(p: float) -> str:
    return "p < 0.01" if p < 0.01 else f"p = {p:.2f}"


def _pair(pair: dict | None) -> str:
    """Won / lost (p), and where the pair spans seeds, the within-seed difference's mean and sd over them, with
    the t-test's p over the seeds where it is defined."""
    if pair is None:
        return "–"
    shown = f"{pair['wins']} / {pair['losses']} ({_p_value(pair['p'])})"
    seeds = pair.get("seeds")  # a column's pairs have it, a task's do not
    if seeds and seeds["sd"] is not None:
        seed_p = "" if seeds["p"] is None else f", {_p_value(seeds['p'])}"
        shown += f"; by seed {seeds['mean']:+.1f} (sd {seeds['sd']:.1f}{seed_p})"
    return shown


def episode_counts(records: list[dict]) -> list[int]:
    """The evaluation episodes per task the cells hold: the budget's, or more for a cell evaluated further."""
    return sorted({len(task["successes"]) for record in records for task in record["per_task"].values()})


def _episodes(counts: list[int]) -> str:
    """`episode_counts` in words: "20", or "20 to 80" when some cells were evaluated further."""
    if not counts:
        return "no"
    return str(counts[0]) if counts[0] == counts[-1] else f"{counts[0]} to {counts[-1]}"


def _paired_table(rows: dict, columns: list[str], heading: str, reference: str) -> list[str]:
    """Each row against `reference` on the same episodes (`paired.py`): only it / only the reference succeeded,
    and the sign test's p; no table when no row shares a column with the reference."""
    compared = [r for r in rows if any(reference in f.get("paired", {}) for f in rows[r]["columns"].values())]
    if not compared:
        return []
    lines = [
        f"### Paired against {_label(reference)}\n",
        "Episodes only this row succeeded on / only the reference did, over the evaluation episodes both ran (the "
        "same seeds), and a two-sided sign test's p; by seed: this row's success minus the reference's within each "
        "training seed, the mean and sd of those differences over the seeds (points), and a t-test's p over the "
        "seeds. The sign test compares two sets of trained policies; a cell moves with its training run, so the "
        "seeds are the sample that speaks to the rows: their p, not the episodes', says whether the rows differ.\n",
        f"| method | {heading} |",
        "|---" * (len(columns) + 1) + "|",
    ]
    for row in _in_variant_order(compared):
        pairs = [rows[row]["columns"].get(column, {}).get("paired", {}).get(reference) for column in columns]
        lines.append(f"| {_label(row)} | {' | '.join(map(_pair, pairs))} |")
    return [*lines, ""]


def _per_task_pairs(rows: dict, column: str, tasks: tuple[str, ...], reference: str) -> list[str]:
    """One column's rows against `reference` task by task, as in `_paired_table`; none when no row has a pair."""
    pairs = {r: rows[r]["columns"].get(column, {}).get("paired", {}).get(reference) for r in rows}
    compared = _in_variant_order(r for r in rows if pairs[r])
    if not compared:
        return []
    lines = [
        f"Won / lost against {_label(reference)}, task by task:\n",
        f"| method | {' | '.join(tasks)} |",
        "|---" * (len(tasks) + 1) + "|",
    ]
    for row in compared:
        lines.append(f"| {_label(row)} | {' | '.join(_pair(pairs[row]['per_task'].get(t)) for t in tasks)} |")
    return [*lines, ""]


def markdown(budget: Budget, rows: dict, skipped: dict[str, str], episodes_per_task: list[int]) -> str:
    """The report's text; `episodes_per_task` as `episode_counts` gives it (a table pools what its cells hold)."""
    columns = _columns(budget)
    episodes = _episodes(episodes_per_task)
    heading = " | ".join(f"{c.split('/')[0]}, {c.split('/')[1]} demos" for c in columns)
    lines = []
    if budget.noisy:
        lines.append(
            f"**Budget `{budget.name}`: a noisy, shortened run** ({_training(budget)}, "
            f"{len(budget.seeds)} seed(s), {episodes} episodes per task); read differences against "
            "the standard errors.\n"
        )
    lines.append(
        f"Success % (mean ± binomial standard error over the pooled episodes; sd: the spread of the seeds' means) "
        f"averaged over "
        f"{len(budget.tasks)} tasks, views {', '.join(budget.views)}, seeds {', '.join(map(str, budget.seeds))}; "
        f"{episodes} evaluation episodes per task and cell. The MLLM backend is named in each row.\n"
    )
    for table, title in TABLES.items():
        own = [r for r in rows if VARIANTS[_variant(r)].table == table]
        if not own:
            continue
        reference = [r for r in rows if table != "paper" and _variant(r) == "oci"]  # OCI heads the other tables
        table_rows = own + reference
        lines += [
            f"### {title}\n",
            f"| method | {heading} | paper (10 / 25 demos) |",
            "|---" * (len(columns) + 2) + "|",
        ]
        for row in _in_variant_order(table_rows):
            cells = [rows[row]["columns"].get(c) for c in columns]
            shown = [_success(c, tuple(budget.seeds)) for c in cells]
            paper = PAPER.get(_variant(row))
            lines.append(f"| {_label(row)} | {' | '.join(shown)} | {f'{paper[0]} / {paper[1]}' if paper else '–'} |")
        lines.append("")
    for reference in REFERENCES:
        lines += _paired_table(rows, columns, heading, reference)
    lines += [
        "### Per task\n",
        "Box sensitivity: how far the action moves when every box in the instruction moves by 0.03 (4 px), over "
        "the spread of the actions across frames (mean of the row's cells; `sensitivity.py`).\n",
    ]
    for column in columns:
        lines += [
            f"{column.split('/')[0]} layout, {column.split('/')[1]} demos:\n",
            f"| method | {' | '.join(budget.tasks)} | box sensitivity |",
            "|---" * (len(budget.tasks) + 2) + "|",
        ]
        for row in _in_variant_order(rows):
            if column not in rows[row]["columns"]:
                continue
            tasks = rows[row]["per_task"][column]
            shown = [f"{tasks[t]['mean']:.0f} ± {tasks[t]['se']:.0f}" if t in tasks else "–" for t in budget.tasks]
            sensitivity = rows[row]["columns"][column].get("box_sensitivity")
            shown.append("–" if sensitivity is None else f"{sensitivity:.3f}")
            lines.append(f"| {_label(row)} | {' | '.join(shown)} |")
        lines.append("")
        for reference in REFERENCES:
            lines += _per_task_pairs(rows, column, budget.tasks, reference)
    if skipped:
        lines.append("Not run: " + "; ".join(f"`{k}` ({v})" for k, v in sorted(skipped.items())) + "\n")
    return "\n".join(lines)


def panel_bars(rows: dict, ordered: list[str], section: str, key: str | None = None) -> list[tuple[str, dict]]:
    """The rows a panel draws and their figures (`rows[row][section]`, or its `key` entry): only rows that have
    a cell there, so a row the budget runs in another column only leaves no bar, rather than one at 0 % that
    reads as a result."""
    bars = [(row, rows[row][section] if key is None else rows[row][section].get(key)) for row in ordered]
    return [(row, figures) for row, figures in bars if figures]


def bar_positions(groups: list[str], bars: list[tuple[str, dict]]) -> tuple[dict[str, list[tuple[str, float]]], float]:
    """Where each row's bars stand: in every group the rows that have a figure there, side by side and centred
    on the group (so a group a row skips shows no gap), all bars one width, that of the fullest group's."""
    members = {g: [row for row, figures in bars if g in figures] for g in groups}
    width = 0.8 / max([1, *map(len, members.values())])
    positions: dict[str, list[tuple[str, float]]] = defaultdict(list)
    for x, group in enumerate(groups):
        for k, row in enumerate(members[group]):
            positions[row].append((group, x + (k - (len(members[group]) - 1) / 2) * width))
    return positions, width


def chart(budget: Budget, rows: dict, path: Path) -> None:
    """First the mean over the tasks per column, each seed's mean a dot on its bar (the seed spread); then Fig.
    4's layout: per task, one bar per method, for every (layout, view, demos) panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    columns = _columns(budget)
    panels = [(c, v) for c in columns for v in budget.views]
    ordered = _in_variant_order(rows)
    colours = {row: f"C{i % 10}" for i, row in enumerate(ordered)}
    fig, axes = plt.subplots(len(panels) + 1, 1, figsize=(11, 3.2 * (len(panels) + 1)), squeeze=False)

    def draw(ax, groups: list[str], bars: list[tuple[str, dict]], dots: bool) -> None:
        positions, width = bar_positions(groups, bars)
        for row, figures in bars:
            placed = positions[row]
            ax.bar(
                [at for _, at in placed],
                [figures[g]["mean"] for g, _ in placed],
                width,
                yerr=[figures[g]["se"] for g, _ in placed],
                capsize=2,
                color=colours[row],
                label=_label(row).replace("`", ""),
            )
            if dots:
                for group, at in placed:
                    seed_means = list(figures[group].get("seed_means", {}).values())
                    ax.plot([at] * len(seed_means), seed_means, "k.", markersize=4)
        ax.set_ylabel("success %")
        ax.set_ylim(0, 105)
        ax.set_xlim(-0.5, len(groups) - 0.5)  # the same groups in every panel, even one without a cell yet

    summary = axes[0, 0]
    draw(summary, columns, panel_bars(rows, ordered, "columns"), dots=True)
    summary.set_xticks(np.arange(len(columns)), [c.replace("/", ", ") + " demos" for c in columns])
    summary.set_title(
        "mean over the tasks (dots: each training seed)" + (" (noisy quick budget)" if budget.noisy else "")
    )
    for ax, (column, view) in zip(axes[1:, 0], panels, strict=True):
        draw(ax, list(budget.tasks), panel_bars(rows, ordered, "per_view", f"{column}/{view}"), dots=False)
        layout, demos = column.split("/")
        ax.set_title(f"{layout} layout, {view} view, {demos} demos" + (" (noisy quick budget)" if budget.noisy else ""))
        ax.set_xticks(np.arange(len(budget.tasks)), [t.replace("_", " ") for t in budget.tasks])
    # Below the panels, not inside one, so the legend never hides a bar; every row has a bar in the summary.
    handles, labels = summary.get_legend_handles_labels()
    ncol = max(1, min(len(labels), 3))
    fig.legend(handles, labels, loc="lower center", ncol=ncol, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, (0.15 + 0.2 * math.ceil(len(labels) / ncol)) / fig.get_figheight(), 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def performance_markdown(performance: dict) -> str:
    lines = [
        "### Run-time costs\n",
        "| | first frame (MLLM included) | select_action per step, median / p95 |",
        "|---|---|---|",
    ]
    for name, figures in performance.get("latency", {}).items():
        lines.append(
            f"| {name.replace('_', ' ')} (`{figures['row']}`) | {figures['first_frame_ms']:.0f} ms | "
            f"{figures['step_median_ms']:.1f} / {figures['step_p95_ms']:.1f} ms |"
        )
    memory = performance.get("eval_memory", {})
    if memory:
        lines += ["", "| lerobot-eval peak resident memory | MiB |", "|---|---|"]
        lines += [f"| {name.replace('_', ' ')} | {m['peak_rss_mib']:.0f} |" for name, m in memory.items()]
    throughput = performance.get("train_samples_per_s", {})
    if throughput:
        lines += ["", "| training throughput (median over cells) | samples/s |", "|---|---|"]
        lines += [f"| {VARIANTS[v].label} | {s:.0f} |" for v, s in throughput.items()]
    return "\n".join(lines) + "\n"


def write_report(
    budget: Budget, out: Path, records: list[dict], skipped: dict[str, str], failed: list[str], performance: dict | None
) -> dict:
    """results.md, results.png and results.json in `out`; the JSON's content."""
    rows = aggregate(records)
    report = {
        "budget": asdict(budget),
        "noisy": budget.noisy,
        "eval_seed": EVAL_SEED,
        **provenance(),
        "rows": rows,
        "cells": sorted(records, key=lambda r: r["key"]),
        "skipped": skipped,
        "failed": failed,
        "performance": performance,
    }
    (out / "results.json").write_text(json.dumps(report, indent=1))
    text = markdown(budget, rows, skipped, episode_counts(records))
    if performance:
        text += f"\n{performance_markdown(performance)}"
    (out / "results.md").write_text(text)
    if rows:
        chart(budget, rows, out / "results.png")
    return report
