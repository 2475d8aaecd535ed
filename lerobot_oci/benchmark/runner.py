"""Run a benchmark budget: record the datasets, annotate them once per backend, then train and evaluate
every cell with LeRobot's own CLIs, saving each finished cell at once so a rerun resumes."""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tqdm import tqdm

from lerobot_oci.benchmark.budgets import LAYOUT_NOISE, Budget
from lerobot_oci.benchmark.cells import (
    EVAL_SEED,
    Cell,
    cell_record,
    dataset_name,
    eval_command,
    evaluated_as_now,
    final_loss,
    successes_per_task,
    train_command,
    training_episodes,
    write_result,
)
from lerobot_oci.benchmark.performance import train_throughput
from lerobot_oci.benchmark.provenance import provenance
from lerobot_oci.benchmark.resume import CellTraining, last_model
from lerobot_oci.benchmark.sensitivity import box_sensitivity
from lerobot_oci.benchmark.variants import backends_for, resolve_variants

COMPLETE_MARKER = ".benchmark_complete"
PREPARE_LOCK = ".preparing.lock"
BACKENDS_FILE = "backends.json"
BIN = Path(sys.executable).parent
DEFAULT_CHECKPOINT_EVERY = 500
"""Training steps between checkpoints a cell resumes from (about 4 minutes of an OCI cell on two cores)."""


class CellFailed(RuntimeError):
    """A LeRobot command of one cell exited non-zero; the message ends with its log's tail."""


@dataclass
class Layout:
    """Where a benchmark run keeps its parts: everything under `out`, except the finished cells' records,
    which may live elsewhere (`cells`, e.g. in the repository, so that a run resumes on another machine)."""

    out: Path
    cells: Path | None = None

    def data(self, layout: str, view: str) -> Path:
        return self.out / "data" / dataset_name(layout, view)

    def run(self, cell: Cell) -> Path:
        return self.out / "runs" / cell.key

    def result(self, cell: Cell) -> Path:
        return (self.cells or self.out / "cells") / f"{cell.key}.json"


@dataclass
class BackendInfo:
    """What the cells need to know of a backend once it has annotated the datasets."""

    unavailable: str | None = None
    flags: list[str] = field(default_factory=list)


def plan(budget: Budget) -> list[Cell]:
    """Every cell of the budget in a stable order: first the rows that run in every column (plain and OCI: the
    comparison the tables are for), then the rows `only` restricts (the ablations); each part seed by seed, so
    a run cut short has whole seeds, and within a seed the columns with more demonstrations first, the moved
    layout (where positions should pay) before the fixed one."""
    restricted = {row for row, _ in budget.only}
    cells = []
    for variant in resolve_variants(list(budget.variants)):
        for backend in backends_for(variant, list(budget.backends)):
            for layout in budget.layouts:
                for view in budget.views:
                    for demos in budget.demos:
                        for seed in budget.seeds:
                            cell = Cell(variant.name, backend, layout, view, demos, seed)
                            if budget.runs_in(cell.row, cell.column):
                                cells.append(cell)
    return sorted(cells, key=lambda c: (c.row in restricted, c.seed, -c.demos, c.layout != "moved"))


def record_datasets(budget: Budget, layout: Layout, workers: int) -> None:
    """One single-view dataset per (layout, view) with the most demonstrations any cell uses; PNG frames
    (not video) because every training step decodes a batch of them."""
    from lerobot_oci.data.record_kitchen import record_kitchen

    for kitchen_layout in budget.layouts:
        for view in budget.views:
            root = layout.data(kitchen_layout, view)
            if (root / COMPLETE_MARKER).exists():
                continue
            if root.exists():
                shutil.rmtree(root)  # an interrupted recording is redone
            logging.info("recording %s", root)
            record_kitchen(
                root,
                tasks=",".join(budget.tasks),
                episodes_per_task=max(budget.demos),
                repo_id=f"local/{dataset_name(kitchen_layout, view)}",
                camera_views=view,
                image_size=budget.image_size,
                layout_noise=LAYOUT_NOISE[kitchen_layout],
                action_noise=budget.action_noise,
                slip_rate=budget.slip_rate,
                workers=workers,
                use_videos=False,
            )
            (root / COMPLETE_MARKER).touch()


def check_held_out(root: Path, first_seed: int, episodes: int) -> None:
    """Refuse to evaluate on a seed the dataset at `root` was recorded from (the recorder's report lists every
    seed it tried): with the same seed an evaluation episode starts exactly where a demonstration did."""
    from lerobot_oci.data.record_kitchen import RECORDING_FILE

    recording = json.loads((root / RECORDING_FILE).read_text())
    tried = {episode["seed"] for episode in recording["episodes"]}
    tried |= {seed for seeds in recording["rejected_seeds"].values() for seed in seeds}
    shared = sorted(tried & set(range(first_seed, first_seed + episodes)))
    if shared:
        raise ValueError(
            f"evaluation seeds {first_seed}..{first_seed + episodes - 1} include {len(shared)} recording seeds of "
            f"{root} (from {shared[0]}): evaluate from other seeds or record with another --seed"
        )


def prepare_backends(budget: Budget, layout: Layout, models: dict[str, str]) -> dict[str, BackendInfo]:
    """Annotate every dataset once per backend the budget's variants use. A backend that cannot load (no
    weights on this machine) is reported as unavailable, and its cells are skipped with that reason."""
    from lerobot_oci.annotations import annotate_dataset
    from lerobot_oci.mllm import MLLMConfig, make_backend

    variants = resolve_variants(list(budget.variants))
    wanted = {v.fixed_backend for v in variants if v.fixed_backend}
    wanted |= {b for b in budget.backends if any(v.uses_mllm for v in variants)}
    infos = {}
    for name in sorted(wanted):
        config = MLLMConfig(backend=name, **({"model": models[name]} if name in models else {}))
        info = BackendInfo(flags=[f"--policy.mllm.model={models[name]}"] if name in models else [])
        try:
            backend = make_backend(config)
            for kitchen_layout in budget.layouts:
                for view in budget.views:
                    annotate_dataset(layout.data(kitchen_layout, view), config, backend=backend)
        except (OSError, ValueError, ImportError) as error:
            info.unavailable = f"{type(error).__name__}: {error}"
            logging.warning("backend %s is unavailable, its cells are skipped: %s", name, info.unavailable)
        infos[name] = info
    return infos


def frames_in(root: Path, episodes: list[int]) -> int:
    """How many frames these episodes of the dataset at `root` hold."""
    from lerobot.datasets import LeRobotDatasetMetadata

    lengths = LeRobotDatasetMetadata(f"local/{root.name}", root=root).episodes["length"]
    return sum(lengths[i] for i in episodes)


def start_logged(command: list[str], log: Path, threads: int) -> subprocess.Popen:
    """Start one of this environment's CLIs (`lerobot-train`, `lerobot-eval`) on `threads` threads with its
    output in `log`."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    env.setdefault("MUJOCO_GL", "egl")
    with log.open("w") as handle:  # the child holds its own copy of the file
        return subprocess.Popen([str(BIN / command[0]), *command[1:]], stdout=handle, stderr=subprocess.STDOUT, env=env)


def run_logged(command: list[str], log: Path, threads: int) -> str:
    """Run one of this environment's CLIs to its end (`start_logged`); its text, or `CellFailed` with the log's
    tail."""
    returncode = start_logged(command, log, threads).wait()
    text = log.read_text(errors="replace")
    if returncode != 0:
        raise CellFailed(f"{' '.join(command[:1])} failed ({log}):\n{text[-3000:]}")
    return text


def _checkpoint(layout: Layout, cell: Cell) -> Path:
    return last_model(layout.run(cell))


def evaluate_checkpoint(
    cell: Cell, budget: Budget, checkpoint: Path, folder: Path, device: str, threads: int, first_seed: int = EVAL_SEED
) -> tuple[dict, float, list[str]]:
    """The cell's `lerobot-eval` on `checkpoint`, logged into `folder` (`eval.log`, `eval/`): each task's
    successes, the seconds it took and the command. A later `first_seed` evaluates further episodes."""
    evaluate = eval_command(cell, budget, checkpoint, folder / "eval", device, first_seed=first_seed)
    per_task, seconds = run_evaluation(evaluate, folder, threads)
    return per_task, seconds, evaluate


def run_evaluation(command: list[str], folder: Path, threads: int) -> tuple[dict, float]:
    """Run an evaluation command whose `--output_dir` is `folder / "eval"`, logged into `folder / "eval.log"`:
    each task's successes and the seconds it took. Probes that wrap `lerobot-eval` run their command here too."""
    shutil.rmtree(folder / "eval", ignore_errors=True)  # what a failed attempt left must not be read as this one's
    folder.mkdir(parents=True, exist_ok=True)
    start = time.monotonic()
    run_logged(command, folder / "eval.log", threads)
    seconds = round(time.monotonic() - start, 1)
    return successes_per_task(json.loads((folder / "eval" / "eval_info.json").read_text())), seconds


def run_cell(
    cell: Cell,
    budget: Budget,
    layout: Layout,
    backend: BackendInfo | None,
    device: str,
    threads: int,
    checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY,
) -> dict:
    """Train and evaluate one cell: from its last checkpoint where an interrupted run of the same training
    command left one (`resume.py`), else from scratch (anything an earlier attempt left is removed first)."""
    data = layout.data(cell.layout, cell.view)
    steps = budget.training_steps(frames_in(data, training_episodes(cell, budget)))
    train = train_command(cell, budget, data, layout.run(cell) / "train", device, steps, checkpoint_every)
    train += backend.flags if backend else []
    training = CellTraining(layout.run(cell), train)
    done = training.resume_point()
    if done is None:
        training.start_afresh()
        done = 0
    else:
        logging.info("%s: resuming its training from the checkpoint at step %d of %d", cell.key, done, steps)
        training.close_interrupted()
    if done < steps:
        command, log = training.begin(done)
        run_logged(command, log, threads)
        training.finish()
    training.prune()
    checkpoint = _checkpoint(layout, cell)
    per_task, eval_seconds, evaluate = evaluate_checkpoint(cell, budget, checkpoint, layout.run(cell), device, threads)
    train_log = training.log()
    record = cell_record(
        cell,
        per_task,
        steps=steps,
        train_seconds=training.seconds(),
        resumed_from=training.resumed_from(),
        eval_seconds=eval_seconds,
        positions=box_sensitivity(checkpoint),
        final_loss=final_loss(train_log),
        train_samples_per_s=train_throughput(train_log, budget.batch_size),
        commands={"train": " ".join(train), "eval": " ".join(evaluate)},
        checkpoint=str(checkpoint),
        code=provenance(),
    )
    write_result(layout.result(cell), record)
    return record


TRAINING_FIELDS = ("steps", "train_seconds", "positions", "final_loss", "train_samples_per_s", "checkpoint", "code")
"""What a re-evaluation keeps of a record: everything its checkpoint's training and its weights determine."""


def reevaluate_cell(record: dict, cell: Cell, budget: Budget, layout: Layout, device: str, threads: int) -> dict:
    """Evaluate a finished cell's checkpoint again on today's seeds (`evaluated_as_now`), keeping what its
    training measured; `evaluated_by` names the code that evaluated it, `code` still the code that trained it."""
    per_task, eval_seconds, evaluate = evaluate_checkpoint(
        cell, budget, _checkpoint(layout, cell), layout.run(cell), device, threads
    )
    kept = {name: record[name] for name in TRAINING_FIELDS}
    kept["resumed_from"] = record.get("resumed_from", [])  # records from before resuming never resumed
    commands = {"train": record["commands"]["train"], "eval": " ".join(evaluate)}
    renewed = cell_record(cell, per_task, eval_seconds=eval_seconds, commands=commands, **kept)
    renewed["evaluated_by"] = provenance()
    write_result(layout.result(cell), renewed)
    return renewed


def _stale(layout: Layout, cell: Cell) -> dict | None:
    """The cell's finished record if it was evaluated on other seeds than today's, else None."""
    path = layout.result(cell)
    record = json.loads(path.read_text()) if path.exists() else None
    return record if record is not None and not evaluated_as_now(record) else None


@contextlib.contextmanager
def preparing_alone(out: Path):
    """Hold `out`'s preparation lock: shards started together on a fresh machine would otherwise record (and
    annotate) the same dataset into one folder at once; the later shards wait, then find the data ready."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / PREPARE_LOCK, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, also if this process dies
        yield


def run_benchmark(
    budget: Budget,
    out: Path,
    *,
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    device: str = "cpu",
    models: dict[str, str] | None = None,
    cells: Path | None = None,
    checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY,
    rows: tuple[str, ...] = (),
) -> list[str]:
    """Run (or resume) every cell of this shard, or only those of `rows` (e.g. `oci_lean[tiny]`) when given;
    the keys of the cells that failed (already logged)."""
    out = Path(out)
    chosen = selected_cells(budget, shard, rows)
    layout = Layout(out, cells)
    with preparing_alone(out):
        record_datasets(budget, layout, workers=max(2, workers))
        for kitchen_layout in budget.layouts:
            for view in budget.views:
                check_held_out(layout.data(kitchen_layout, view), EVAL_SEED, budget.eval_episodes)
        backends = prepare_backends(budget, layout, models or {})
    write_result(out / BACKENDS_FILE, {name: asdict(info) for name, info in backends.items()})
    todo = [c for c in chosen if (not layout.result(c).exists() or _stale(layout, c)) and not _unavailable(c, backends)]
    skipped = [c for c in chosen if _unavailable(c, backends)]
    for cell in skipped:
        logging.warning("skipping %s: backend %s unavailable", cell.key, cell.backend)
    logging.info(
        "%d cells in this shard: %d done, %d to run, %d skipped",
        len(chosen),
        len(chosen) - len(todo) - len(skipped),
        len(todo),
        len(skipped),
    )
    threads = max(1, (os.cpu_count() or 1) // workers)
    failed = []
    with (
        ThreadPoolExecutor(max_workers=workers) as pool,
        tqdm(total=len(todo), desc="benchmark cells", unit="cell") as bar,
    ):
        futures = {}
        for cell in todo:
            stale = _stale(layout, cell)
            if stale is not None and _checkpoint(layout, cell).exists():
                logging.info("%s was evaluated on other seeds: evaluating its checkpoint again", cell.key)
                job = pool.submit(reevaluate_cell, stale, cell, budget, layout, device, threads)
            else:  # new, or stale without its checkpoint on this machine: trained again
                job = pool.submit(
                    run_cell, cell, budget, layout, backends.get(cell.backend), device, threads, checkpoint_every
                )
            futures[job] = cell
        for future in as_completed(futures):
            cell = futures[future]
            try:
                record = future.result()
                bar.set_postfix_str(f"{cell.key}: {record['success_rate']:.0%}")
            except CellFailed as error:
                logging.error("cell %s failed: %s", cell.key, error)
                failed.append(cell.key)
            bar.update()
    return failed


def selected_cells(budget: Budget, shard: tuple[int, int] = (0, 1), rows: tuple[str, ...] = ()) -> list[Cell]:
    """The cells a run takes on: every `n`-th of the budget's from `i` (`shard`), of `rows` alone when given."""
    if (error := unknown_rows(budget, rows)) is not None:
        raise ValueError(error)
    index, count = shard
    return [c for c in plan(budget) if not rows or c.row in rows][index::count]


def unknown_rows(budget: Budget, rows: tuple[str, ...]) -> str | None:
    """What is wrong with `rows` for this budget, in one line, or None when each is one of its rows."""
    known = list(dict.fromkeys(c.row for c in plan(budget)))
    unknown = [row for row in rows if row not in known]
    if not unknown:
        return None
    return f"--rows {', '.join(unknown)}: not a row of the {budget.name} budget; its rows: {', '.join(known)}"


def _unavailable(cell: Cell, backends: dict[str, BackendInfo]) -> bool:
    return cell.backend is not None and backends[cell.backend].unavailable is not None
