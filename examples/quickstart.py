"""End to end on the embedded defaults, offline: data in LeRobot's format -> lerobot-train -> reload -> score.

    .venv/bin/python examples/quickstart.py [--out outputs/quickstart] [--steps 300]

The task is a small synthetic reach: two camera views show a red cube and a blue distractor on a table;
the arm (its 2-d position is the state) must step towards the cube. Each episode's task string is the
object-centric instruction written from the scene's ground-truth boxes (the role the `sim` MLLM backend
plays on Kitchen), so the policy can read where the cube is from the text. The script trains with the
stock `lerobot-train --policy.type=oci` and no other policy flag, reloads `checkpoints/last` through
LeRobot's factory, reports the action error on held-out episodes against predicting the mean action,
and draws one held-out frame with its boxes and the predicted step.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.datasets import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from matplotlib.patches import Rectangle
from tqdm import tqdm

from lerobot_oci import AugmentedInstruction

SIZE = 64
CAMERAS = ("observation.images.front", "observation.images.side")
CUBE, DISTRACTOR = (220, 40, 40), (40, 70, 220)
ROBOT_BOX = (0.35, 0.0, 0.65, 0.2)  # the arm's base at the top of the front view
N_FRAMES = 10


def _box(centre: np.ndarray, half: float = 0.06) -> tuple[float, float, float, float]:
    x, y = np.clip(centre, half, 1 - half)
    return (round(x - half, 3), round(y - half, 3), round(x + half, 3), round(y + half, 3))


def _render(cube: np.ndarray, distractor: np.ndarray, arm: np.ndarray, mirror: bool) -> np.ndarray:
    image = np.full((SIZE, SIZE, 3), 150, dtype=np.uint8)
    for centre, colour, half in ((cube, CUBE, 0.06), (distractor, DISTRACTOR, 0.06), (arm, (30, 30, 30), 0.03)):
        x0, y0, x1, y1 = (np.array(_box(centre, half)) * SIZE).astype(int)
        image[y0:y1, x0:x1] = colour
    return image[:, ::-1].copy() if mirror else image


def _episode(rng: np.random.Generator) -> tuple[list[dict], str, dict]:
    cube, distractor = rng.uniform(0.15, 0.85, 2), rng.uniform(0.15, 0.85, 2)
    arm = np.array([0.5, 0.15])
    task = AugmentedInstruction.from_boxes(
        "move the gripper to the red cube", {"red cube": _box(cube)}, ROBOT_BOX
    ).to_text()
    frames = []
    for _ in range(N_FRAMES):
        step = np.clip(cube - arm, -0.1, 0.1)
        frames.append(
            {
                CAMERAS[0]: _render(cube, distractor, arm, mirror=False),
                CAMERAS[1]: _render(cube, distractor, arm, mirror=True),
                "observation.state": np.concatenate([arm, np.zeros(7)]).astype(np.float32),
                "action": np.concatenate([step * 10, np.zeros(7)]).astype(np.float32),
                "task": task,
            }
        )
        arm = arm + step
    return frames, task, {"cube": _box(cube), "distractor": _box(distractor)}


def make_dataset(root: Path, n_episodes: int, seed: int) -> list[dict]:
    """Write the reach demonstrations as a LeRobot v3 dataset; return each episode's scene facts."""
    image = {"dtype": "image", "shape": (SIZE, SIZE, 3), "names": ["height", "width", "channels"]}
    vector = {"dtype": "float32", "shape": (9,), "names": [f"joint_{i}" for i in range(9)]}
    features = {CAMERAS[0]: image, CAMERAS[1]: image, "observation.state": vector, "action": dict(vector)}
    dataset = LeRobotDataset.create("local/oci_quickstart", fps=10, root=root, features=features, use_videos=False)
    rng, scenes = np.random.default_rng(seed), []
    for _ in tqdm(range(n_episodes), desc=f"recording {root.name}"):
        frames, task, boxes = _episode(rng)
        for frame in frames:
            dataset.add_frame(frame)
        dataset.save_episode()
        scenes.append({"task": task, **boxes})
    dataset.finalize()
    return scenes


def train(dataset_root: Path, output: Path, steps: int) -> Path:
    """The stock LeRobot training CLI with OCI's embedded defaults."""
    command = [
        str(Path(sys.executable).parent / "lerobot-train"),
        "--dataset.repo_id=local/oci_quickstart",
        f"--dataset.root={dataset_root}",
        "--policy.type=oci",
        "--policy.push_to_hub=false",
        f"--steps={steps}",
        "--batch_size=16",
        f"--save_freq={steps}",
        "--log_freq=50",
        "--num_workers=0",
        f"--output_dir={output}",
        "--wandb.enable=false",
    ]
    print("$", " ".join(command), flush=True)
    subprocess.run(command, check=True)
    return output / "checkpoints" / "last" / "pretrained_model"


def evaluate(
    checkpoint: Path, train_mean: torch.Tensor, test_root: Path, scenes: list[dict], picture: Path
) -> tuple[float, float]:
    """Held-out action MSE of the reloaded policy, and of predicting the training mean action."""
    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.pretrained_path = checkpoint
    test = LeRobotDataset("local/oci_quickstart", root=test_root)
    policy = make_policy(config, ds_meta=test.meta)
    preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path=str(checkpoint))
    errors, baseline, first = [], [], None
    for index in tqdm(range(len(test)), desc="held-out frames"):
        frame = torch.utils.data.default_collate([test[index]])
        target = frame.pop("action")[0]
        if frame["frame_index"].item() == 0:
            policy.reset()
        action = postprocessor(policy.select_action(preprocessor(dict(frame))))[0]
        errors.append(((action - target)[:2] ** 2).mean().item())
        baseline.append(((train_mean - target)[:2] ** 2).mean().item())
        if first is None:
            first = (frame, action)
    _draw(first[0], first[1], scenes[0], picture)
    return float(np.mean(errors)), float(np.mean(baseline))


def _draw(frame: dict, action: torch.Tensor, scene: dict, path: Path) -> None:
    image = frame[CAMERAS[0]][0].permute(1, 2, 0).numpy()
    fig, ax = plt.subplots(figsize=(5, 5.8))
    ax.imshow(image, extent=(0, 1, 1, 0))
    for name, colour in (("cube", "yellow"), ("distractor", "white")):
        x0, y0, x1, y1 = scene[name]
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, color=colour, lw=2))
        ax.text(x0, y0 - 0.01, name, color=colour, fontsize=9)
    arm = frame["observation.state"][0, :2].numpy()
    dx, dy = action[:2].numpy() / 10.0
    ax.arrow(arm[0], arm[1], dx, dy, color="lime", width=0.008, length_includes_head=True)
    ax.set_title("held-out frame: boxes and the predicted step (green)", fontsize=9)
    ax.set_xlabel("\n".join(scene["task"][i : i + 70] for i in range(0, len(scene["task"]), 70)), fontsize=7)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("outputs/quickstart"))
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--train-episodes", type=int, default=40)
    args = parser.parse_args()
    shutil.rmtree(args.out, ignore_errors=True)
    args.out.mkdir(parents=True)
    make_dataset(args.out / "train_data", args.train_episodes, seed=0)
    scenes = make_dataset(args.out / "test_data", 5, seed=1)
    checkpoint = train(args.out / "train_data", args.out / "train", args.steps)
    train_mean = torch.as_tensor(
        LeRobotDataset("local/oci_quickstart", root=args.out / "train_data").meta.stats["action"]["mean"]
    )
    mse, mean_mse = evaluate(checkpoint, train_mean, args.out / "test_data", scenes, args.out / "heldout_frame.png")
    print(f"held-out action MSE (x, y): OCI {mse:.4f} vs predicting the mean {mean_mse:.4f}")
    print(f"checkpoint: {checkpoint}\npicture: {args.out / 'heldout_frame.png'}")


if __name__ == "__main__":
    main()
