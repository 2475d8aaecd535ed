"""How much of the benchmark to run: the grid of cells and the training and evaluation effort per cell.

`quick` fits 2 CPU cores in under an hour: one view, the fixed layout, 25 demonstrations, one seed, four
variants (five cells with the two backends) and 1000 training steps, so its numbers are noisy and every output
says so. `standard` is the smallest grid that can tell OCI from plain: the left view, both layouts, 10 and 25
demonstrations, three seeds, 20 evaluation episodes per task, `plain` and `oci[tiny]` in every column and the
ablations, the oracle and three rows beyond the paper in `moved/25`; each cell trains a fixed number of epochs
(the steps rule) in fp32, every row with action chunks (`ACTION_CHUNKS`). `full` is the protocol (both views,
every variant, 50 evaluation episodes per task): weeks of CPU, a day or two on a GPU. Every budget runs cell by
cell (each finished cell is saved; a rerun skips it; `--workers` and `--shard` split the grid).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from lerobot_oci.benchmark.variants import ACTION_CHUNKS

LAYOUT_NOISE = {"fixed": 0.0, "moved": 0.05, "far": 0.10}
"""Each layout's `--env.layout_noise`: `far` (objects spread about twice as far as in `moved`) is in no budget's
grid; probes ask for it (`examples/probe_long_tasks.py --layout far`) to see whether wider spread boxes teach a
policy to aim by them."""


@dataclass(frozen=True)
class Budget:
    name: str
    tasks: tuple[str, ...]
    views: tuple[str, ...]
    layouts: tuple[str, ...]
    demos: tuple[int, ...]
    seeds: tuple[int, ...]
    variants: tuple[str, ...]
    backends: tuple[str, ...]
    batch_size: int
    eval_episodes: int
    """Evaluation episodes per task (the cell's success rate is over len(tasks) times this)."""
    eval_batch_size: int = 10
    image_size: int = 128
    num_workers: int = 1
    train_flags: tuple[str, ...] = ()
    """Extra `lerobot-train` flags for every cell (e.g. a smaller network for a smoke test)."""
    eval_flags: tuple[str, ...] = ()
    steps: int = 0
    """Training steps of every cell (set this or `epochs`)."""
    epochs: float = 0.0
    """Passes over each cell's own demonstrations: steps = ceil(epochs x frames / batch_size), so a 10-demo
    cell trains on as many repeats of its data as a 25-demo one (set this or `steps`)."""
    only: tuple[tuple[str, tuple[str, ...]], ...] = ()
    """Rows that run in some columns only, e.g. `("oci_no_abs[tiny]", ("moved/25",))`; rows not named here
    run in every `layout/demos` column."""
    noisy: bool = False
    """Whether the budget is too small for its numbers to be read as the method's."""
    action_noise: float = 0.0
    """DART-style recording (`record-kitchen --action-noise`): the arm executes the expert's action plus
    N(0, action_noise) while the datasets keep the expert's own, so they show corrections; 0 records clean."""
    slip_rate: float = 0.0
    """Recording with slips (`record-kitchen --slip-rate`): that share of the episodes has the arm pushed once while
    it holds the handle, so some demonstrations show the expert grasping a lost handle again; 0 records none."""

    def __post_init__(self) -> None:
        unknown = [layout for layout in self.layouts if layout not in LAYOUT_NOISE]
        if unknown:
            raise ValueError(f"unknown layout(s) {unknown}; choose from {sorted(LAYOUT_NOISE)}")
        if min(self.demos) < 1 or self.eval_episodes < 1:
            raise ValueError("demos and eval_episodes must be at least 1")
        if (self.steps > 0) == (self.epochs > 0):
            raise ValueError(f"a budget sets either steps or epochs (got steps={self.steps}, epochs={self.epochs})")

    def runs_in(self, row: str, column: str) -> bool:
        """Whether the row (`variant` or `variant[backend]`) has a cell in the `layout/demos` column."""
        columns = dict(self.only).get(row)
        return columns is None or column in columns

    def training_steps(self, frames: int) -> int:
        """The steps rule for a cell whose demonstrations hold `frames` frames."""
        return self.steps or math.ceil(self.epochs * frames / self.batch_size)


STANDARD_EPOCHS = 60.0
"""The standard budget's steps rule (README, "The steps rule"): in the pilot run the plain policy's success
rose from 36 % at 30 epochs to 56 % at 61, most on the long tasks, while its held-out loss had flattened. It
still rises after 60 (the README's "The steps rule"); the grid was trained at 60, so 60 it stays."""

ALL_TASKS = ("slide_cabinet", "hinge_cabinet", "light_switch", "bottom_burner", "microwave")

BUDGETS = {
    "quick": Budget(
        name="quick",
        tasks=ALL_TASKS,
        views=("left",),
        layouts=("fixed",),
        demos=(25,),
        seeds=(0,),
        variants=("plain", "r3m", "oci", "oci_no_fr"),
        backends=("tiny", "sim"),
        steps=1000,
        batch_size=64,
        eval_episodes=10,
        noisy=True,
    ),
    "standard": Budget(
        name="standard",
        tasks=ALL_TASKS,
        views=("left",),
        layouts=("fixed", "moved"),
        demos=(10, 25),
        seeds=(0, 1, 2),
        variants=(
            "plain",
            "oci",
            "oci_no_abs",
            "oci_no_rel",
            "oci_no_fr",
            "oci_box_tokens",
            "oci_lean",
            "oci_approach",
        ),
        backends=("tiny", "sim"),
        only=tuple(
            (row, ("moved/25",))
            for row in (
                "oci_no_abs[tiny]",
                "oci_no_rel[tiny]",
                "oci_no_fr[tiny]",
                "oci_no_fr[sim]",
                "oci_box_tokens[tiny]",
                "oci_lean[tiny]",
                "oci_approach[tiny]",
            )
        ),
        epochs=STANDARD_EPOCHS,
        batch_size=64,
        eval_episodes=20,
        # Every row predicts 10-step chunks with temporal ensembling: in five-task plain fixed/25 cells the single-step
        # head reached 49 % (microwave 10 %), chunks 76 and 63 % in two seeds (95 and 60 %); the errors that compound
        # along the long tasks' arcs are what the averaged chunks repair (examples/results/benchmark_standard_notes.md,
        # "The long tasks on their own").
        train_flags=ACTION_CHUNKS,
        # No --policy.use_amp: bf16 autocast pays only on CPUs with native bf16 (AMX, avx512_bf16: there it halved an
        # OCI cell at the same success over three seeds); on one without it a step was 2.5x slower (1379 vs 547 ms), and
        # fp32 computes the same numbers on every machine a cell may run on.
    ),
    "full": Budget(
        name="full",
        tasks=ALL_TASKS,
        views=("left", "right"),
        layouts=("fixed", "moved"),
        demos=(10, 25),
        seeds=(0, 1, 2),
        variants=(
            "plain",
            "r3m",
            "blip2",
            "oci",
            "oci_no_abs",
            "oci_no_rel",
            "oci_no_fr",
            "oci_chunks",
            "oci_shift",
            "oci_last_stage",
            "oci_box_tokens",
            "oci_lean",
            "oci_approach",
            "oci_fr_dropout",
        ),
        backends=("tiny", "sim"),
        steps=20000,
        batch_size=64,
        eval_episodes=50,
    ),
}
