"""How much of the expert's action the kitchen's true position explains beyond the robot's own state.

Behaviour cloning can only learn to use the boxes in the instruction if knowing where the kitchen is helps to
predict the demonstrator's action. Per task, on a recorded Kitchen dataset, this fits the action from
(state, step) and from (state, step, the true kitchen offset of `meta/kitchen_recording.json`) with the same
regressor, cross-validated over whole episodes (5 folds), and prints the held-out R^2 of both, over all steps
and over the approach (the first 10 steps, where the arm aims at the handle). The gap is an upper bound on
what any position source (the `sim` oracle, the `tiny` MLLM's boxes) can add to the training loss; the
regressor is extremely randomised trees (scikit-learn, which the embedded MiniLM's sentence-transformers
installs), flexible enough that a small gap is not the model's limit.

    .venv/bin/python examples/probe_position_information.py --root outputs/benchmark_standard/data/kitchen-moved-left
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd
from sklearn.ensemble import ExtraTreesRegressor
from sklearn.model_selection import GroupKFold

from lerobot_oci.benchmark.provenance import provenance
from lerobot_oci.benchmark.sensitivity import APPROACH_STEPS
from lerobot_oci.envs.kitchen.tasks import TASKS


def load_frames(root: Path) -> tuple[pd.DataFrame, dict[int, dict]]:
    """The dataset's state, action and step per frame (no images), and the recording's record per episode."""
    columns = ["observation.state", "action", "frame_index", "episode_index"]
    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise SystemExit(f"{root}: no data/chunk-*/file-*.parquet; give a dataset made by lerobot-oci record-kitchen")
    frames = pd.concat([pd.read_parquet(file, columns=columns) for file in files], ignore_index=True)
    recording = root / "meta" / "kitchen_recording.json"
    if not recording.exists():
        raise SystemExit(f"{recording}: missing; only datasets made by lerobot-oci record-kitchen store the offsets")
    episodes = {e["episode_index"]: e for e in json.loads(recording.read_text())["episodes"]}
    return frames, episodes


def held_out_predictions(features: np.ndarray, action: np.ndarray, episodes: np.ndarray) -> np.ndarray:
    """The action predicted for each frame by a regressor that never saw the frame's episode."""
    predicted = np.zeros_like(action)
    for train, test in GroupKFold(n_splits=5).split(features, action, episodes):
        model = ExtraTreesRegressor(n_estimators=200, min_samples_leaf=3, random_state=0, n_jobs=1)
        predicted[test] = model.fit(features[train], action[train]).predict(features[test])
    return predicted


def r2(action: np.ndarray, predicted: np.ndarray) -> float:
    return float(1 - ((action - predicted) ** 2).sum() / ((action - action.mean(0)) ** 2).sum())


def probe_task(frames: pd.DataFrame, episodes: dict[int, dict], task: str) -> dict:
    rows = frames[frames["episode_index"].map(lambda e: episodes[e]["task"] == task)]
    state = np.stack(rows["observation.state"].to_numpy())
    action = np.stack(rows["action"].to_numpy())
    episode = rows["episode_index"].to_numpy()
    step = rows["frame_index"].to_numpy()
    # The kitchen moves in the table's plane only; its height offset is always 0.
    offset = np.stack([episodes[e]["kitchen_offset"][:2] for e in episode])
    own = np.column_stack([state, step])
    from_state = held_out_predictions(own, action, episode)
    with_offset = held_out_predictions(np.column_stack([own, offset]), action, episode)
    approach = step < APPROACH_STEPS
    return {
        "task": task,
        "episodes": len(np.unique(episode)),
        "offset_std_cm": (100 * offset.std(0)).round(2).tolist(),
        "r2_state": r2(action, from_state),
        "r2_state_and_offset": r2(action, with_offset),
        "approach_r2_state": r2(action[approach], from_state[approach]),
        "approach_r2_state_and_offset": r2(action[approach], with_offset[approach]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, required=True, help="a dataset made by lerobot-oci record-kitchen")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args()
    frames, episodes = load_frames(args.root)
    recorded = {e["task"] for e in episodes.values()}
    rows = [probe_task(frames, episodes, task) for task in TASKS if task in recorded]
    print("| task | episodes | offset std x / y (cm) | R^2 from state, step / + true offset | approach (steps 0-9) |")
    print("|---|---|---|---|---|")
    for row in rows:
        x, y = row["offset_std_cm"]
        print(
            f"| {row['task']} | {row['episodes']} | {x:.1f} / {y:.1f} "
            f"| {row['r2_state']:.3f} / {row['r2_state_and_offset']:.3f} "
            f"| {row['approach_r2_state']:.3f} / {row['approach_r2_state_and_offset']:.3f} |"
        )
    if args.json:
        args.json.write_text(json.dumps({**provenance(), "root": str(args.root), "tasks": rows}, indent=1))


if __name__ == "__main__":
    main()
