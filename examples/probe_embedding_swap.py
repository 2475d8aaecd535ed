"""Does a trained OCI checkpoint key its actions to the episode's MLLM embedding? The embedding-swap sensitivity.

Feature reuse reads the MLLM's embedding of each episode's first frame. In the fixed layout the augmented text
is nearly one string per task, but the embedding differs in every episode, so it can name the demonstration.
On frames of the checkpoint's training data this gives each frame the embedding of another training episode
of the same task (the frame, its state and its text unchanged) and reports the mean change of the action over
the spread of the actions across the frames, as `sensitivity.py` does for the boxes. Near 0: the policy treats
the embeddings of one task alike; rising with the epochs: it keys its actions to them.

    RUN=outputs/probe_long_tasks/oci_fixed5_e120/runs/oci-tiny-fixed-left-25demos-seed0/train/checkpoints
    .venv/bin/python examples/probe_embedding_swap.py $RUN/005000/pretrained_model $RUN/last/pretrained_model \\
        [--frames 256] [--json examples/results/embedding_swap.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

import lerobot_policy_oci  # noqa: F401  (registers the oci policy type with LeRobot)
from lerobot_oci.benchmark.provenance import provenance
from lerobot_oci.benchmark.sensitivity import action_spread, load_trained_policy
from lerobot_oci.constants import OBS_MLLM_EMBEDDING


def swap_partners(episodes: np.ndarray, tasks: np.ndarray) -> np.ndarray:
    """For each frame, the position of a frame of the same task from another episode (the next such frame in
    order, wrapping round), or -1 where its task has frames of one episode only."""
    partners = np.full(len(episodes), -1)
    for task in np.unique(tasks):
        same = np.flatnonzero(tasks == task)
        for k, i in enumerate(same):
            others = [j for j in np.roll(same, -k - 1) if episodes[j] != episodes[i]]
            partners[i] = others[0] if others else -1
    return partners


def measure(checkpoint: Path, frames: int, seed: int = 0) -> dict:
    trained = load_trained_policy(checkpoint)
    if trained is None or not trained.policy.config.use_feature_reuse:
        raise SystemExit(f"{checkpoint}: no feature reuse, so no embedding to swap; give an OCI checkpoint")
    rows = np.random.default_rng(seed).choice(len(trained.frame_index), size=frames, replace=False)
    items = [trained.dataset[int(i)] for i in rows]
    partners = swap_partners(
        np.array([int(item["episode_index"]) for item in items]), np.array([int(item["task_index"]) for item in items])
    )
    kept = partners >= 0
    batch = trained.preprocessor(torch.utils.data.default_collate([items[i] for i in np.flatnonzero(kept)]))
    # positions among the kept frames of each kept frame's partner (a partner is always kept: it has one too)
    position = np.cumsum(kept) - 1
    swapped = {**batch, OBS_MLLM_EMBEDDING: batch[OBS_MLLM_EMBEDDING][position[partners[kept]]]}
    policy = trained.policy
    policy.reset()  # the text features are cached per episode; the texts are the same in both passes
    actions = policy.predict_action_chunk(batch)[:, 0]
    policy.reset()
    swapped_actions = policy.predict_action_chunk(swapped)[:, 0]
    change = (swapped_actions - actions).norm(dim=-1).mean()
    return {"embedding_swap_sensitivity": float(change / action_spread(actions)), "frames": int(kept.sum())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoints", type=Path, nargs="+", help="pretrained_model folders of OCI cells")
    parser.add_argument("--frames", type=int, default=256)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args()
    missing = [str(c) for c in args.checkpoints if not (c / "config.json").is_file()]
    if missing:
        raise SystemExit(f"no config.json in {', '.join(missing)}: give .../checkpoints/last/pretrained_model folders")
    rows = []
    print("| checkpoint | frames | embedding-swap sensitivity |\n|---|---|---|")
    with torch.no_grad():
        for checkpoint in args.checkpoints:
            figures = measure(checkpoint, args.frames)
            rows.append({"checkpoint": str(checkpoint), **figures})
            print(f"| {checkpoint} | {figures['frames']} | {figures['embedding_swap_sensitivity']:.3f} |")
    if args.json:
        args.json.write_text(json.dumps({**provenance(), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
