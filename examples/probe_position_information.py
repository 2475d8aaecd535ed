"""How much of the expert's action the kitchen's true position explains beyond the robot's own state.

Behaviour cloning can only learn to use the boxes in the instruction if knowing where the kitchen is helps to
predict the demonstrator's action. Per task, on a recorded Kitchen dataset, this fits the action from
(state, step) and from (state, step, the true kitchen offset the recorder stored) with the same
regressor, cross-validated over whole episodes (5 folds), and prints the held-out R^2 of both, over all steps
and over the approach (the first 10 steps, where the arm aims at the handle). The gap is an upper bound on
what any position source (the `sim` oracle, the `tiny` MLLM's boxes) can add to the training loss; the
regressor is extremely randomised trees (scikit-learn, which the embedded MiniLM's sentence-transformers
installs).

Pooled over the approach the trees understate it: the arm's state tells where it is heading from the second
step on, so the offset's share is largest at step 0. So the approach is also split at steps 0, 1-2 and 3-9,
each fitted by a ridge regression on (state, step) and on (state, step, offset), the demonstrator's response to
an offset of a few cm being close to linear. From that fit comes the demonstrator's own box sensitivity, the
figure `lerobot_oci/benchmark/sensitivity.py` measures for a policy: the change of the (normalised) action on
the approach frames when the task object's box moves by `--shifts` in x and y, through the offset that moves
it that far (the camera's map from offset to box centre, fitted on the recorded first-frame boxes), over the
spread of the approach actions. A policy that reads the boxes as the demonstrator acts on the positions would
score about as much.

    .venv/bin/python examples/probe_position_information.py --root outputs/benchmark_standard/data/kitchen-moved-left
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd
from sklearn.ensemble import ExtraTreesRegressor
from sklearn.linear_model import RidgeCV
from sklearn.model_selection import GroupKFold

from lerobot_oci.benchmark.provenance import provenance
from lerobot_oci.benchmark.sensitivity import APPROACH_STEPS, action_spread
from lerobot_oci.data.record_kitchen import recorded_episodes
from lerobot_oci.envs.kitchen.tasks import TASKS


def load_frames(root: Path) -> tuple[pd.DataFrame, dict[int, dict]]:
    """The dataset's state, action and step per frame (no images), and the recording's record per episode."""
    columns = ["observation.state", "action", "frame_index", "episode_index"]
    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise SystemExit(f"{root}: no data/chunk-*/file-*.parquet; give a dataset made by lerobot-oci record-kitchen")
    frames = pd.concat([pd.read_parquet(file, columns=columns) for file in files], ignore_index=True)
    try:
        return frames, recorded_episodes(root)
    except FileNotFoundError as error:
        raise SystemExit(f"{error}, with the offsets this probe needs") from None


STEP_GROUPS = ((0, 1), (1, 3), (3, APPROACH_STEPS))
"""The approach in three parts: the first step (the arm has not moved, its state knows nothing of the kitchen),
the next two, and the rest."""


def _trees() -> ExtraTreesRegressor:
    return ExtraTreesRegressor(n_estimators=200, min_samples_leaf=3, random_state=0, n_jobs=1)


def _ridge() -> RidgeCV:
    return RidgeCV(alphas=np.logspace(-6, 2, 9))


def held_out_predictions(features: np.ndarray, action: np.ndarray, episodes: np.ndarray, model=_trees) -> np.ndarray:
    """The action predicted for each frame by a regressor (`model()`) that never saw the frame's episode."""
    predicted = np.zeros_like(action)
    for train, test in GroupKFold(n_splits=5).split(features, action, episodes):
        predicted[test] = model().fit(features[train], action[train]).predict(features[test])
    return predicted


def r2(action: np.ndarray, predicted: np.ndarray) -> float:
    return float(1 - ((action - predicted) ** 2).sum() / ((action - action.mean(0)) ** 2).sum())


def task_arrays(frames: pd.DataFrame, episodes: dict[int, dict], task: str) -> tuple[np.ndarray, ...]:
    """One task's frames as arrays: state, action, episode, step and the episode's kitchen offset (x, y)."""
    rows = frames[frames["episode_index"].map(lambda e: episodes[e]["task"] == task)]
    state = np.stack(rows["observation.state"].to_numpy())
    action = np.stack(rows["action"].to_numpy())
    episode = rows["episode_index"].to_numpy()
    step = rows["frame_index"].to_numpy()
    # The kitchen moves in the table's plane only; its height offset is always 0.
    offset = np.stack([episodes[e]["kitchen_offset"][:2] for e in episode])
    return state, action, episode, step, offset


def probe_task(frames: pd.DataFrame, episodes: dict[int, dict], task: str) -> dict:
    state, action, episode, step, offset = task_arrays(frames, episodes, task)
    own = np.column_stack([state, step])
    from_state = held_out_predictions(own, action, episode)
    with_offset = held_out_predictions(np.column_stack([own, offset]), action, episode)
    approach = step < APPROACH_STEPS
    by_step = []
    for first, end in STEP_GROUPS:
        part = (step >= first) & (step < end)
        own_part = np.column_stack([state[part], np.eye(APPROACH_STEPS)[step[part]]])
        fits = [
            held_out_predictions(features, action[part], episode[part], _ridge)
            for features in (own_part, np.column_stack([own_part, offset[part]]))
        ]
        scores = [r2(action[part], fit) for fit in fits]
        by_step.append({"steps": [first, end - 1], "r2_state": scores[0], "r2_state_and_offset": scores[1]})
    return {
        "task": task,
        "episodes": len(np.unique(episode)),
        "offset_std_cm": (100 * offset.std(0)).round(2).tolist(),
        "r2_state": r2(action, from_state),
        "r2_state_and_offset": r2(action, with_offset),
        "approach_r2_state": r2(action[approach], from_state[approach]),
        "approach_r2_state_and_offset": r2(action[approach], with_offset[approach]),
        "approach_linear_by_step": by_step,
    }


def box_centre_map(episodes: list[dict], object_name: str, view: str) -> np.ndarray:
    """The camera's map from the kitchen's offset (m, x and y) to the object's box centre (normalised): the 2 x 2
    A of centre = A @ offset + c, fitted on the first-frame boxes the recorder stored."""
    offset = np.array([e["kitchen_offset"][:2] for e in episodes])
    boxes = np.array([e["first_boxes"][view][object_name] for e in episodes])
    centre = (boxes[:, :2] + boxes[:, 2:]) / 2
    fit = np.linalg.lstsq(np.column_stack([offset, np.ones(len(offset))]), centre, rcond=None)[0]
    return fit[:2].T


def demonstrator_box_sensitivity(
    frames: pd.DataFrame, episodes: dict[int, dict], action_std: np.ndarray, shift: float, view: str = "left"
) -> dict:
    """The demonstrator's box sensitivity on the approach frames and on the first frames (all tasks pooled, as
    the policy's is), and per task the offset a box shift of `shift` stands for; see the module's docstring."""
    actions, changes, first, tasks = [], [], [], {}
    for task in sorted({e["task"] for e in episodes.values()}):
        recorded = [e for e in episodes.values() if e["task"] == task]
        needed_offset = np.linalg.solve(box_centre_map(recorded, TASKS[task].object_name, view), [shift, shift])
        state, action, _, step, offset = task_arrays(frames, episodes, task)
        approach = step < APPROACH_STEPS
        state, step, offset = state[approach], step[approach], offset[approach]
        action = action[approach] / action_std  # the policy's MEAN_STD units
        one_hot = np.eye(APPROACH_STEPS)[step]
        # The offset's effect may differ from step to step: one (step, offset) product per step and axis.
        per_step_offset = (one_hot[:, :, None] * offset[:, None, :]).reshape(len(offset), -1)
        model = _ridge().fit(np.column_stack([state, one_hot, per_step_offset]), action)
        response = model.coef_[:, -per_step_offset.shape[1] :].reshape(action.shape[1], APPROACH_STEPS, 2)
        change = np.linalg.norm(np.einsum("asx,x->sa", response, needed_offset), axis=1)[step]
        actions.append(action)
        changes.append(change)
        first.append(step == 0)
        tasks[task] = {"offset_cm": (100 * needed_offset).round(1).tolist(), "mean_change": float(change.mean())}
    action, change, first = np.concatenate(actions), np.concatenate(changes), np.concatenate(first)
    return {
        "shift": shift,
        "approach": float(change.mean() / action_spread(action)),
        # Over its own frames' spread, as a policy's figure is.
        "step_0": float(change[first].mean() / action_spread(action[first])),
        "tasks": tasks,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, required=True, help="a dataset made by lerobot-oci record-kitchen")
    parser.add_argument("--shifts", type=float, nargs="+", default=[0.008, 0.03], help="box shifts (0.008: 1 px)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args()
    frames, episodes = load_frames(args.root)
    recorded = {e["task"] for e in episodes.values()}
    rows = [probe_task(frames, episodes, task) for task in TASKS if task in recorded]
    action_std = np.asarray(json.loads((args.root / "meta" / "stats.json").read_text())["action"]["std"])
    demonstrator = [demonstrator_box_sensitivity(frames, episodes, action_std, shift) for shift in args.shifts]
    print("| task | episodes | offset std x / y (cm) | R^2 from state, step / + true offset | approach (steps 0-9) |")
    print("|---|---|---|---|---|")
    for row in rows:
        x, y = row["offset_std_cm"]
        print(
            f"| {row['task']} | {row['episodes']} | {x:.1f} / {y:.1f} "
            f"| {row['r2_state']:.3f} / {row['r2_state_and_offset']:.3f} "
            f"| {row['approach_r2_state']:.3f} / {row['approach_r2_state_and_offset']:.3f} |"
        )
    print("\n| task | ridge R^2, step 0: state, step / + true offset | steps 1-2 | steps 3-9 |\n|---|---|---|---|")
    for row in rows:
        parts = [f"{p['r2_state']:.2f} / {p['r2_state_and_offset']:.2f}" for p in row["approach_linear_by_step"]]
        print(f"| {row['task']} | {' | '.join(parts)} |")
    print(
        "\n| box shift | the offset it stands for (cm, per task) | demonstrator's box sensitivity, approach / step 0 |"
    )
    print("|---|---|---|")
    for figures in demonstrator:
        offsets = ", ".join(
            f"{task} ({v['offset_cm'][0]:.1f}, {v['offset_cm'][1]:.1f})" for task, v in figures["tasks"].items()
        )
        print(f"| {figures['shift']} | {offsets} | {figures['approach']:.3f} / {figures['step_0']:.3f} |")
    if args.json:
        result = {**provenance(), "root": str(args.root), "tasks": rows, "demonstrator_box_sensitivity": demonstrator}
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
