"""How much of the benchmark to run: the grid of cells and the training and evaluation effort per cell.

`quick` fits 2 CPU cores in under an hour: one view, the fixed layout, 25 demonstrations, one seed, four
variants (five cells with the two backends) and 1000 training steps, so its numbers are noisy and every output
says so. `full` is the protocol (both views, both layouts, 10 and 25 demonstrations, three seeds, every
variant, 50 evaluation episodes per task): weeks of CPU, a day or two on a GPU, run cell by cell (each finished
cell is saved; a rerun skips it; `--workers` and `--shard` split the grid).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

LAYOUT_NOISE = {"fixed": 0.0, "moved": 0.05}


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
    steps: int
    batch_size: int
    eval_episodes: int
    """Evaluation episodes per task (the cell's success rate is over len(tasks) times this)."""
    eval_batch_size: int = 10
    image_size: int = 128
    num_workers: int = 1
    train_flags: tuple[str, ...] = ()
    """Extra `lerobot-train` flags for every cell (e.g. a smaller network for a smoke test)."""
    eval_flags: tuple[str, ...] = ()
    noisy: bool = False
    """Whether the budget is too small for its numbers to be read as the method's."""

    def __post_init__(self) -> None:
        unknown = [layout for layout in self.layouts if layout not in LAYOUT_NOISE]
        if unknown:
            raise ValueError(f"unknown layout(s) {unknown}; choose from {sorted(LAYOUT_NOISE)}")
        if min(self.demos) < 1 or self.steps < 1 or self.eval_episodes < 1:
            raise ValueError("demos, steps and eval_episodes must be at least 1")

    def with_overrides(self, **changes) -> Budget:
        return replace(self, **{k: v for k, v in changes.items() if v is not None})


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
        ),
        backends=("tiny", "sim"),
        steps=20000,
        batch_size=64,
        eval_episodes=50,
    ),
}
