"""Does a trained OCI checkpoint key its actions to the episode's MLLM embedding? The embedding-swap sensitivity.

Feature reuse reads the MLLM's embedding of each episode's first frame. In the fixed layout the augmented text
is nearly one string per task, but the embedding differs in every episode, so it can name the demonstration.
On frames of the checkpoint's training data this gives each frame the embedding of another training episode
of the same task (the frame, its state and its text unchanged) and reports the mean change of the action over
the spread of the actions across the frames, as `sensitivity.py` does for the boxes. Near 0: the policy treats
the embeddings of one task alike; rising with the epochs: it keys its actions to them. The control gives each
frame an embedding of another task: how far the feature-reuse path moves the action at all.

    RUN=outputs/probe_long_tasks/oci_fixed5_e120/runs/oci-tiny-fixed-left-25demos-seed0/train/checkpoints
    .venv/bin/python examples/probe_embedding_swap.py $RUN/005000/pretrained_model $RUN/last/pretrained_model \\
        [--frames 256] [--json examples/results/embedding_swap.json]
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from probe_box_sensitivity import check_checkpoints, checkpoint_parser

import lerobot_policy_oci  # noqa: F401  (registers the oci policy type with LeRobot)
from lerobot_oci.benchmark.provenance import provenance
from lerobot_oci.benchmark.sensitivity import action_spread, load_trained_policy
from lerobot_oci.constants import OBS_MLLM_EMBEDDING


def swap_partners(episodes: np.ndarray, tasks: np.ndarray, same_task: bool = True) -> np.ndarray:
    """For each frame, the position of the next frame in order (wrapping round) of the same task from another
    episode, or with `same_task=False` of another task (the control: an embedding the path should react to);
    -1 where there is none."""
    partners = np.full(len(episodes), -1)
    for i in range(len(episodes)):
        order = np.roll(np.arange(len(episodes)), -i - 1)
        fits = [j for j in order if (tasks[j] == tasks[i]) == same_task and episodes[j] != episodes[i]]
        partners[i] = fits[0] if fits else -1
    return partners


def swap_sensitivity(policy, batch: dict, actions: torch.Tensor, partners: np.ndarray) -> dict:
    """The mean change of the first action when each frame with a partner takes its partner's embedding, over
    the spread of the unswapped `actions` across all the frames."""
    kept = partners >= 0
    own = np.arange(len(partners))
    swapped = {**batch, OBS_MLLM_EMBEDDING: batch[OBS_MLLM_EMBEDDING][np.where(kept, partners, own)]}
    policy.reset()  # the text features are cached per episode; the texts are the same in both passes
    swapped_actions = policy.predict_action_chunk(swapped)[:, 0]
    change = (swapped_actions - actions)[kept].norm(dim=-1).mean()
    return {"sensitivity": float(change / action_spread(actions)), "frames": int(kept.sum())}


def measure(checkpoint: Path, frames: int, seed: int = 0) -> dict:
    """Both swaps on the same `frames` frames of the checkpoint's training data, against one unswapped pass."""
    trained = load_trained_policy(checkpoint)
    if not trained.policy.config.use_feature_reuse:
        raise SystemExit(f"{checkpoint}: no feature reuse, so no embedding to swap; give an OCI checkpoint")
    rows = np.random.default_rng(seed).choice(len(trained.frame_index), size=frames, replace=False)
    items = [trained.dataset[int(i)] for i in rows]
    episodes = np.array([int(item["episode_index"]) for item in items])
    tasks = np.array([int(item["task_index"]) for item in items])
    batch = trained.preprocessor(torch.utils.data.default_collate(items))
    trained.policy.reset()
    actions = trained.policy.predict_action_chunk(batch)[:, 0]
    return {
        name: swap_sensitivity(trained.policy, batch, actions, swap_partners(episodes, tasks, same_task))
        for name, same_task in (("same_task", True), ("other_task", False))
    }


def main() -> None:
    args = checkpoint_parser(__doc__, frames=256).parse_args()
    check_checkpoints(args.checkpoints)
    rows = []
    print("| checkpoint | frames | same task, other episode | other task (control) |\n|---|---|---|---|")
    with torch.no_grad():
        for checkpoint in args.checkpoints:
            figures = measure(checkpoint, args.frames)
            rows.append({"checkpoint": str(checkpoint), **figures})
            same, other = figures["same_task"], figures["other_task"]
            print(f"| {checkpoint} | {same['frames']} | {same['sensitivity']:.4f} | {other['sensitivity']:.4f} |")
    if args.json:
        args.json.write_text(json.dumps({**provenance(), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
