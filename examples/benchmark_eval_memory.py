"""Print the peak resident memory of a cell's own `lerobot-eval`, cut to one batch of short episodes per task.

A cell's evaluation (five tasks, a batch of 10 envs each) is what runs beside trainings in the benchmark, so its
peak decides how many fit in memory at once. The envs' simulators and renderers are most of it and are all built
by the first step of each task, so a few steps per episode give the same peak as whole episodes, in a minute:

    .venv/bin/python examples/benchmark_eval_memory.py examples/results/probe_long_tasks/oci_moved5_amp_pair-seed3.json

The record's checkpoint must be on this machine. To compare with an older commit in one run, point PYTHONPATH at
a worktree of it (`lerobot-eval` inherits it):
    git worktree add /tmp/before <commit>
    PYTHONPATH=/tmp/before .venv/bin/python examples/benchmark_eval_memory.py RECORD; .venv/bin/python examples/...
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from probe_more_episodes import check_checkpoint_here

import lerobot_oci
from lerobot_oci.benchmark.cells import command_flag
from lerobot_oci.benchmark.performance import peak_eval_memory

REPLACED = ("--output_dir=", "--eval.n_episodes=", "--env.episode_length=")
"""What of the record's evaluation command this replaces: where it writes, how many episodes, how long."""


def short_eval_command(record: dict, episode_length: int, output: Path) -> list[str]:
    """The record's `lerobot-eval` command with one batch per task of `episode_length`-step episodes."""
    flags = record["commands"]["eval"].split()
    batch = int(command_flag(record, "eval", "--eval.batch_size"))
    kept = [f for f in flags if not f.startswith(REPLACED)]
    return [*kept, f"--eval.n_episodes={batch}", f"--env.episode_length={episode_length}", f"--output_dir={output}"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("record", type=Path, help="a cell record whose checkpoint is on this machine")
    parser.add_argument("--episode-length", type=int, default=5, help="steps per evaluation episode")
    args = parser.parse_args()
    record = json.loads(args.record.read_text())
    check_checkpoint_here(args.record, record, "benchmark_eval_memory")
    with tempfile.TemporaryDirectory() as folder:
        command = short_eval_command(record, args.episode_length, Path(folder) / "eval")
        figures = peak_eval_memory(command, Path(sys.executable).parent, Path(folder) / "eval.log")
    tasks, batch = command_flag(record, "eval", "--env.task"), command_flag(record, "eval", "--eval.batch_size")
    print(f"code: {lerobot_oci.__file__}")
    print(
        f"lerobot-eval of {record['key']}, tasks {tasks}, a batch of {batch} envs each, {args.episode_length}-step "
        f"episodes: peak resident memory {figures['peak_rss_mib']:.0f} MiB"
    )


if __name__ == "__main__":
    main()
