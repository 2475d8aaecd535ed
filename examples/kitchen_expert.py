"""Strict success of the scripted Kitchen expert, per task, over seeded starts, in the fixed layout and with the
kitchen moved (±`--layout-noise` metres): the figures the demonstrations rest on, and how far the task object's
box moves over those starts.

    .venv/bin/python examples/kitchen_expert.py --seeds 50
"""

from __future__ import annotations

import argparse
import json
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from lerobot_oci.benchmark.provenance import provenance
from lerobot_oci.envs.kitchen.tasks import TASKS


def evaluate_cell(task: str, layout_noise: float, seeds: int) -> dict:
    """One (task, layout) cell: the expert from `seeds` seeded starts (rendering one small view: pictures do
    not change the physics, so the figures are those of a full-size recording)."""
    from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv
    from lerobot_oci.envs.kitchen.expert import ScriptedExpert, rollout

    env = FrankaKitchenEnv(task=task, camera_views="left", image_size=32, layout_noise=layout_noise)
    expert = ScriptedExpert(env)
    centres = [_object_centre(env, seed) for seed in range(seeds)]
    results = [rollout(env, expert, seed) for seed in range(seeds)]
    env.close()
    lengths = [steps for ok, steps in results if ok]
    return {
        "task": task,
        "layout_noise": layout_noise,
        "seeds": seeds,
        "successes": len(lengths),
        "mean_steps": sum(lengths) / max(1, len(lengths)),
        "max_steps": max(lengths, default=0),
        "horizon": TASKS[task].max_episode_steps,
        "failed_seeds": [seed for seed, (ok, _) in enumerate(results) if not ok],
        # How far the layout moves what the instruction's box points at: the spread of its centre over the starts.
        "object_centre_std": float(np.linalg.norm(np.std(centres, axis=0))),
    }


def _object_centre(env, seed: int) -> tuple[float, float]:
    """The task object's box centre in the left view (fractions of the frame) at the start of a seeded episode."""
    env.reset(seed=seed)
    box = env.object_boxes("left")[env.current_task.object_name]
    return (box[0] + box[2]) / 2, (box[1] + box[3]) / 2


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=50)
    parser.add_argument("--layout-noise", type=float, default=0.05)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("outputs/kitchen_expert.json"))
    args = parser.parse_args()
    cells = [(task, noise, args.seeds) for noise in (0.0, args.layout_noise) for task in TASKS]
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(pool.map(evaluate_cell, *zip(*cells, strict=True)))
    print("| task | layout | strict success | mean / max steps | horizon | object box centre spread |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        layout = "fixed" if row["layout_noise"] == 0 else f"moved (layout_noise={row['layout_noise']})"
        rate = 100 * row["successes"] / row["seeds"]
        print(
            f"| {row['task']} | {layout} | {row['successes']}/{row['seeds']} ({rate:.0f} %) "
            f"| {row['mean_steps']:.1f} / {row['max_steps']} | {row['horizon']} "
            f"| {row['object_centre_std'] * 128:.2f} px of a 128 px frame |"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    record = {**provenance(), "args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}
    args.out.write_text(json.dumps(record, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
