"""Print what one training sample costs to load from a recorded dataset, as `lerobot-train`'s data workers
load it: one frame, then one frame with a chunk of future actions through LeRobot's own query and through the
plugin's single-column query (`lerobot_oci/data/delta_query.py`), on one thread.

    .venv/bin/python examples/benchmark_data_loading.py --root outputs/benchmark_standard/data/kitchen-fixed-left

(a Kitchen recording: `lerobot-oci record-kitchen --help`; any LeRobot v3 dataset with an `action` works).
"""

from __future__ import annotations

import argparse
import random
import statistics
import time
from pathlib import Path

import torch
from lerobot.datasets import LeRobotDataset
from lerobot.utils.constants import ACTION

from lerobot_oci.data.delta_query import install_column_delta_queries


def per_sample_ms(dataset: LeRobotDataset, indices: list[int]) -> float:
    """The median of five passes' mean time per `dataset[i]` over `indices` (the first sample warms up)."""
    dataset[indices[0]]
    passes = []
    for _ in range(5):
        start = time.perf_counter()
        for index in indices:
            dataset[index]
        passes.append((time.perf_counter() - start) / len(indices) * 1e3)
    return statistics.median(passes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, required=True, help="a LeRobot dataset folder (with meta/info.json)")
    parser.add_argument("--chunk", type=int, default=10, help="future actions per sample (the policy's chunk)")
    parser.add_argument("--samples", type=int, default=200, help="random frames per pass")
    args = parser.parse_args()
    torch.set_num_threads(1)  # as in one of lerobot-train's data workers

    plain = LeRobotDataset("local/dataset", root=args.root)
    chunk = {ACTION: [step / plain.fps for step in range(args.chunk)]}
    indices = random.Random(0).sample(range(len(plain)), min(args.samples, len(plain)))
    figures = {"one frame": per_sample_ms(plain, indices)}
    figures[f"+ {args.chunk} actions, LeRobot's query"] = per_sample_ms(
        LeRobotDataset("local/dataset", root=args.root, delta_timestamps=chunk), indices
    )
    if install_column_delta_queries():
        figures[f"+ {args.chunk} actions, one-column query"] = per_sample_ms(
            LeRobotDataset("local/dataset", root=args.root, delta_timestamps=chunk), indices
        )
    else:
        print("this LeRobot reads delta keys one column at a time itself: no backport to compare")
    print(f"{len(plain)} frames in {args.root}; ms per sample, one thread:")
    for name, ms in figures.items():
        print(f"  {name:<36} {ms:7.2f}")


if __name__ == "__main__":
    main()
