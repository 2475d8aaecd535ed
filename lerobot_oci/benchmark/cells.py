"""One benchmark cell: a (variant, backend, layout, view, demos, seed) policy, trained by `lerobot-train`
and evaluated by `lerobot-eval` on every task, and the record it leaves behind."""

from __future__ import annotations

import json
import os
import re
from dataclasses import asdict, dataclass
from pathlib import Path

from lerobot_oci.benchmark.budgets import LAYOUT_NOISE, Budget
from lerobot_oci.benchmark.variants import VARIANTS

EVAL_SEED = 10_000_000
"""First evaluation seed, the same for every cell (paired comparisons). An episode's seed fixes its start (arm,
kitchen offset), so no evaluation seed may be a seed the recorder tried: it tries seed s of task i from
i * 100_000 (recording seed 0), so 10^7 stays clear of up to 100 tasks. (Until 2026-12-17 it was 100_000,
the hinged cabinet's first recording seed: its evaluation episodes restarted its training demonstrations.)"""


@dataclass(frozen=True)
class Cell:
    variant: str
    backend: str | None
    layout: str
    view: str
    demos: int
    seed: int

    @property
    def key(self) -> str:
        return f"{self.variant}-{self.backend or 'none'}-{self.layout}-{self.view}-{self.demos}demos-seed{self.seed}"

    @property
    def row(self) -> str:
        """The table row: the variant and the backend that rewrote its instructions."""
        return self.variant if self.backend is None else f"{self.variant}[{self.backend}]"

    @property
    def column(self) -> str:
        """The results column: `layout/demos`."""
        return f"{self.layout}/{self.demos}"


def dataset_name(layout: str, view: str) -> str:
    return f"kitchen-{layout}-{view}"


def training_episodes(cell: Cell, budget: Budget) -> list[int]:
    """The cell's first `demos` demonstrations of each task (the recorded episodes are round-robin)."""
    return list(range(cell.demos * len(budget.tasks)))


def train_command(
    cell: Cell, budget: Budget, data_root: Path, output: Path, device: str, steps: int, checkpoint_every: int
) -> list[str]:
    """`lerobot-train` on the cell's demonstrations for `steps` steps (the budget's steps rule), saving a
    checkpoint to resume from every `checkpoint_every` steps and at the end."""
    episodes = ",".join(map(str, training_episodes(cell, budget)))
    return [
        "lerobot-train",
        f"--dataset.repo_id=local/{dataset_name(cell.layout, cell.view)}",
        f"--dataset.root={data_root}",
        f"--dataset.episodes=[{episodes}]",
        "--policy.type=oci",
        "--policy.push_to_hub=false",
        f"--policy.device={device}",
        *VARIANTS[cell.variant].policy_flags(cell.backend),
        *budget.train_flags,
        f"--steps={steps}",
        f"--batch_size={budget.batch_size}",
        f"--save_freq={min(checkpoint_every, steps)}",
        f"--log_freq={max(1, steps // 20)}",
        f"--num_workers={budget.num_workers}",
        f"--seed={cell.seed}",
        f"--output_dir={output}",
        "--wandb.enable=false",
    ]


def eval_command(
    cell: Cell, budget: Budget, checkpoint: Path, output: Path, device: str, first_seed: int = EVAL_SEED
) -> list[str]:
    """Stock `lerobot-eval` with one vector env per task, so `eval_info.json` reports each task; a task's
    episode i starts from seed `first_seed + i`, so a later first seed evaluates further episodes."""
    return [
        "lerobot-eval",
        f"--policy.path={checkpoint}",
        f"--policy.device={device}",
        "--env.type=kitchen",
        f"--env.task={','.join(budget.tasks)}",
        "--env.split_tasks=true",
        f"--env.camera_views={cell.view}",
        f"--env.image_size={budget.image_size}",
        f"--env.layout_noise={LAYOUT_NOISE[cell.layout]}",
        *budget.eval_flags,
        f"--eval.n_episodes={budget.eval_episodes}",
        f"--eval.batch_size={min(budget.eval_batch_size, budget.eval_episodes)}",
        "--eval.use_async_envs=false",
        f"--seed={first_seed}",
        f"--output_dir={output}",
    ]


def command_flag(record: dict, stage: str, name: str) -> str | None:
    """The value a cell record's `stage` command ("train" or "eval") gave the flag `name` (`--dataset.root`), or
    None if it gave none: probes read a finished cell's data, episodes and settings back from its record.

    A record keeps each command as its words joined by spaces (`run_cell`); no value the commands above write
    holds a space."""
    prefix = f"{name}="
    return next(
        (word.removeprefix(prefix) for word in record["commands"][stage].split() if word.startswith(prefix)), None
    )


def successes_per_task(eval_info: dict) -> dict[str, list[bool]]:
    """Each task's per-episode successes from `lerobot-eval`'s `eval_info.json` (split_tasks layout)."""
    per_task = {
        entry["task_group"]: [bool(s) for s in entry["metrics"]["successes"]] for entry in eval_info["per_task"]
    }
    if not per_task:
        raise ValueError("eval_info.json holds no per-task results (was the env built with split_tasks=true?)")
    return per_task


# lerobot-train's logged loss; it writes small ones in scientific notation ("loss:6.5e-02")
LOGGED_LOSS = r"\bloss:([0-9.]+(?:e-?\d+)?)"


def final_loss(train_log: str) -> float | None:
    """The last `loss:` lerobot-train logged."""
    found = re.findall(LOGGED_LOSS, train_log)
    return float(found[-1]) if found else None


def write_result(path: Path, record: dict) -> None:
    """Write atomically: a half-written record never marks a cell as done."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(".tmp")
    partial.write_text(json.dumps(record, indent=1))
    os.replace(partial, path)


def cell_record(cell: Cell, per_task: dict[str, list[bool]], eval_seed: int = EVAL_SEED, **details) -> dict:
    episodes = [s for successes in per_task.values() for s in successes]
    return {
        "key": cell.key,
        "cell": asdict(cell),
        "success_rate": sum(episodes) / len(episodes),
        "n_episodes": len(episodes),
        "per_task": {task: {"success_rate": sum(s) / len(s), "successes": s} for task, s in per_task.items()},
        "eval_seed": eval_seed,
        **details,
    }


def evaluated_as_now(record: dict) -> bool:
    """Whether a finished cell was evaluated on today's seeds; a record from before `eval_seed` was kept
    (or with another) must be evaluated again before it joins a table."""
    return record.get("eval_seed") == EVAL_SEED
