"""A cell's training that survives an interruption: it resumes from its last checkpoint on the next run.

A standard cell trains for 30-60 minutes on two cores, and a session that ends or a machine that stops kills
it. `lerobot-train` saves a checkpoint every `checkpoint_every` steps, and the next run of the runner resumes
from the last one with LeRobot's own `--resume=true` (weights, optimizer, scheduler, RNG and the data order's
position), provided the cell's training command is the one that wrote it; any other command starts afresh.
The record names the steps it resumed from (`resumed_from`) and counts only the seconds that led to its
weights.

A resumed cell is not the run it interrupted: LeRobot restores the RNG before the data loader draws its seed
from it, so every dropout mask after the resume differs (`examples/probe_resume.py`: weights 0.002 apart 20
steps later; equal with dropout off). It is another draw of the same training, as far from the uninterrupted
run as another seed may be (README, "A cell moves with its training run").
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

COMMAND_FILE = "train_command.json"
ATTEMPTS_FILE = "train_attempts.json"


def checkpoints_in(run: Path) -> Path:
    """Where `lerobot-train --output_dir=RUN/train` keeps its checkpoints (`last` the newest complete one)."""
    return run / "train" / "checkpoints"


def last_model(run: Path) -> Path:
    """The newest complete checkpoint's policy folder (what `lerobot-eval --policy.path` and a resume read)."""
    return checkpoints_in(run) / "last" / "pretrained_model"


@dataclass
class CellTraining:
    """The training of one cell in its run folder: the command, the checkpoints and each attempt at it."""

    folder: Path
    command: list[str]

    @property
    def checkpoints(self) -> Path:
        return checkpoints_in(self.folder)

    def resume_point(self) -> int | None:
        """The step of the last checkpoint a run of this same command left, or None: start afresh."""
        saved = self.folder / COMMAND_FILE
        last = self.checkpoints / "last"  # LeRobot points `last` at a checkpoint only once it is fully written
        if not last.exists() or not saved.exists() or json.loads(saved.read_text()) != self.command:
            return None
        return int(last.resolve().name)

    def start_afresh(self) -> None:
        """Remove whatever an earlier attempt (with another command, or without a checkpoint) left."""
        if self.folder.exists():
            shutil.rmtree(self.folder)
        self.folder.mkdir(parents=True)
        (self.folder / COMMAND_FILE).write_text(json.dumps(self.command))

    def _attempts(self) -> list[dict]:
        path = self.folder / ATTEMPTS_FILE
        return json.loads(path.read_text()) if path.exists() else []

    def _save(self, attempts: list[dict]) -> None:
        (self.folder / ATTEMPTS_FILE).write_text(json.dumps(attempts, indent=1))

    def close_interrupted(self) -> None:
        """An attempt killed after the last checkpoint counts until that checkpoint was written (not at all if
        the checkpoint is older: it was killed before writing one)."""
        attempts = self._attempts()
        if attempts and "ended" not in attempts[-1]:
            written = (self.checkpoints / "last").resolve().stat().st_mtime
            attempts[-1]["ended"] = max(written, attempts[-1]["started"])
            self._save(attempts)

    def _log_path(self, from_step: int) -> Path:
        return self.folder / ("train.log" if from_step == 0 else f"train-from-{from_step}.log")

    def begin(self, from_step: int) -> tuple[list[str], Path]:
        """The command and log of an attempt training from `from_step`; when it began is noted."""
        self._save([*self._attempts(), {"from_step": from_step, "started": time.time()}])
        if from_step == 0:
            return self.command, self._log_path(0)
        config = last_model(self.folder) / "train_config.json"
        return [self.command[0], f"--config_path={config}", "--resume=true"], self._log_path(from_step)

    def finish(self) -> None:
        """The attempt that reached the last step ended now."""
        attempts = self._attempts()
        attempts[-1]["ended"] = time.time()
        self._save(attempts)

    def prune(self) -> None:
        """Once training is done, only the last checkpoint is kept (an OCI cell's are 160 MB each)."""
        kept = (self.checkpoints / "last").resolve()
        for checkpoint in self.checkpoints.iterdir():
            if checkpoint.name.isdigit() and checkpoint != kept:
                shutil.rmtree(checkpoint)

    def seconds(self) -> float:
        """Training seconds that led to the weights: each attempt until the checkpoint the next one resumed
        from (work after it was lost, and is not counted)."""
        return round(sum(a["ended"] - a["started"] for a in self._attempts()), 1)

    def resumed_from(self) -> list[int]:
        return [a["from_step"] for a in self._attempts()[1:]]

    def log(self) -> str:
        """Every attempt's `lerobot-train` output, in order (the last loss is the final one)."""
        logs = dict.fromkeys(self._log_path(a["from_step"]) for a in self._attempts())  # a retry rewrites its log
        return "".join(path.read_text(errors="replace") for path in logs if path.exists())
