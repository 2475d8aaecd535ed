"""`lerobot-oci train-mllm --out DIR`: the embedded position-aware MLLM from nothing, on this machine.

Stage by stage, each resumable: the Kitchen tuning sets (`DIR/data/train`, randomised scenes; `DIR/data/heldout`,
unseen seeds and held-out wordings), then the paper's two training stages (referring detection, then rewrites;
`DIR/model/checkpoints/` lets an interrupted run continue), then the held-out scores, written into the model card
`DIR/model/README.md`. Use the result with `--policy.mllm.backend=tiny --policy.mllm.model=DIR/model`.
"""

from __future__ import annotations

import argparse
import json
import shutil
from dataclasses import asdict
from pathlib import Path

import torch

from lerobot_oci.envs.kitchen.randomise import SceneRandomisation
from lerobot_oci.mllm.tuning_data import INFO_FILE, load_tuning_samples, make_tuning_data

HELDOUT_SEED_OFFSET = 7919
CARD = """# tiny position-aware MLLM (lerobot-oci)

A {parameters:,}-parameter vision-language model trained from scratch by `lerobot-oci train-mllm` on this
project's Kitchen tuning sets: referring detection first (stage 1), then instruction rewrites mixed with
referring (stage 2), the paper's two stages at small scale. It answers the rewrite prompt with each referred
object's name, box (location tokens, {bins} bins per axis) and direction to the robot, then the robot's box;
the `tiny` backend writes the paper's augmented text around the user's own words.

Use: `--policy.mllm.backend=tiny --policy.mllm.model=<this folder>`.

## Training
- data: {train_scenes} randomised Kitchen scenes x 2 views ({train_referring} referring pairs, {train_rewrites}
  rewrite samples); scenes randomise the kitchen's place, the arm's start, camera poses, lights, the objects'
  joint states and the kettle
- {steps} steps, {wall_minutes:.1f} min wall time ({machine})
- settings: `training.json`

## Held-out scores ({heldout_scenes} unseen scenes x 2 views, randomised, held-out wordings)
| mean IoU (referred object) | direction accuracy | answers that parse | robot-box IoU | referring mean IoU |
|---|---|---|---|---|
| {mean_iou:.3f} | {direction_pct:.1f} % | {parse_pct:.1f} % | {robot_iou:.3f} | {referring_iou:.3f} |

## Limits
Trained on the five Franka Kitchen tasks' objects and the robot arm only, at 128 px; names outside that
vocabulary become unknown words. It proves the pipeline a learned MLLM needs (pixels in, positions and an
embedding out), not open-vocabulary grounding.
"""


def train_mllm(
    out: Path,
    scenes: int,
    heldout_scenes: int,
    paraphrases: int,
    steps: int | None,
    seed: int,
    stop_at_step: int | None = None,
) -> dict:
    """Run (or resume) every stage; the held-out scores (none when the training stopped at `stop_at_step`)."""
    from lerobot_oci.mllm.tiny.inference import load_tiny_vlm
    from lerobot_oci.mllm.tiny.training import TinyTrainConfig, evaluate_samples, train_tiny_vlm

    data = out / "data"
    splits = {
        "train": {"scenes": scenes, "paraphrases": paraphrases, "seed": seed, "held_out_wordings": False,
                  "randomisation": SceneRandomisation()},
        "heldout": {"scenes": heldout_scenes, "paraphrases": 2, "seed": seed + HELDOUT_SEED_OFFSET,
                    "held_out_wordings": True, "randomisation": SceneRandomisation()},
    }  # fmt: skip
    for split, kwargs in splits.items():
        folder = data / split
        if (folder / INFO_FILE).exists():
            made = json.loads((folder / INFO_FILE).read_text())
            wanted = {**kwargs, "randomisation": asdict(kwargs["randomisation"])}
            if {k: made.get(k) for k in wanted} != wanted:
                raise ValueError(f"{folder} was made with other settings than {wanted}; use a new --out")
        else:  # info.json is written last: a half-written set is redone
            shutil.rmtree(folder, ignore_errors=True)
            print(make_tuning_data(folder, **kwargs).summary())
    train_config = TinyTrainConfig() if steps is None else TinyTrainConfig(steps=steps)
    training = train_tiny_vlm(data / "train", out / "model", train_config=train_config, stop_at_step=stop_at_step)
    if training.get("stopped"):
        return {"scores": None, "training": training, "settings": asdict(train_config)}
    model, vocabulary = load_tiny_vlm(out / "model")
    scores = evaluate_samples(model, vocabulary, load_tuning_samples(data / "heldout"))
    (out / "model" / "heldout_scores.json").write_text(json.dumps(scores, indent=1))
    info = json.loads((data / "train" / INFO_FILE).read_text())
    lines = {k: len((data / "train" / f).read_text().splitlines()) for k, f in
             (("referring", "referring.jsonl"), ("rewrite", "rewrite.jsonl"))}  # fmt: skip
    card = CARD.format(
        parameters=sum(p.numel() for p in model.parameters()),
        bins=vocabulary.bins,
        train_scenes=info["scenes"],
        train_referring=lines["referring"],
        train_rewrites=lines["rewrite"],
        steps=train_config.steps,
        wall_minutes=training["wall_time_s"] / 60,
        machine=f"{torch.get_num_threads()} CPU threads" if not torch.cuda.is_available() else "CUDA",
        heldout_scenes=heldout_scenes,
        mean_iou=scores["rewrite_box_iou"],
        direction_pct=100 * scores["rewrite_direction_accuracy"],
        parse_pct=100 * scores["rewrite_parse_rate"],
        robot_iou=scores["rewrite_robot_iou"],
        referring_iou=scores["referring_iou"],
    )
    (out / "model" / "README.md").write_text(card)
    return {"scores": scores, "training": training, "settings": asdict(train_config)}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="folder for the data, checkpoints and the model")
    parser.add_argument("--scenes", type=int, default=1200, help="randomised training scenes (x2 views)")
    parser.add_argument(
        "--heldout-scenes", type=int, default=500, help="unseen scenes (x2 views) the card's scores come from"
    )
    parser.add_argument("--paraphrases", type=int, default=4, help="extra wordings per rewrite instruction")
    parser.add_argument("--steps", type=int, default=None, help="training steps (default: the default config's)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--stop-at-step", type=int, default=None, help="end at the first checkpoint from this step on; rerun to resume"
    )


def run(args: argparse.Namespace) -> int:
    result = train_mllm(
        args.out, args.scenes, args.heldout_scenes, args.paraphrases, args.steps, args.seed, args.stop_at_step
    )
    if result["scores"] is None:
        print(f"stopped at step {result['training']['steps']}; run the same command again to resume")
        return 0
    print(json.dumps(result["scores"], indent=1))
    model = args.out / "model"
    print(f"model and card in {model}; use --policy.mllm.backend=tiny --policy.mllm.model={model}")
    return 0
