"""Pictures of the Kitchen benchmark: the ground-truth boxes of every task's object and of the robot arm drawn
on both views (projected boxes solid, segmentation boxes dashed), and, given a recorded dataset, a grid of its
frames (first, middle and last frame of one episode per task, both views).

    .venv/bin/python examples/kitchen_pictures.py --dataset-root outputs/kitchen_demos
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from lerobot_oci.envs.kitchen.tasks import TASKS


def _draw_box(ax, box, size: int, color: str, label: str | None = None, dashed: bool = False) -> None:
    x0, y0, x1, y1 = (value * size for value in box)
    style = "--" if dashed else "-"
    ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, color=color, linestyle=style, lw=1.5))
    if label:
        ax.text(x0, y0 - 2, label, color=color, fontsize=7, backgroundcolor=(0, 0, 0, 0.4))


def draw_boxes(out: Path, size: int = 224, seed: int = 0) -> None:
    from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv

    env = FrankaKitchenEnv(task="all", image_size=size)
    fig, axes = plt.subplots(
        len(TASKS), len(env.view_names), figsize=(4 * len(env.view_names), 4 * len(TASKS)), squeeze=False
    )
    for row, task in enumerate(TASKS):
        obs, _ = env.reset(seed=seed, options={"task": task})
        for col, view in enumerate(env.view_names):
            ax = axes[row, col]
            ax.imshow(obs["pixels"][view])
            masks = env.segmentation_boxes(view)
            for (name, box), color in zip(env.object_boxes(view).items(), ("red", "cyan"), strict=True):
                _draw_box(ax, box, size, color, f"{name} {[float(v) for v in box]}")
                if masks[name] is not None:
                    _draw_box(ax, masks[name], size, color, dashed=True)
            ax.set_title(f"{task} / {view}: {env.task_description}", fontsize=8)
            ax.axis("off")
    env.close()
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    print(f"wrote {out}")


def draw_frame_grid(dataset_root: Path, repo_id: str, out: Path) -> None:
    from lerobot.datasets import LeRobotDataset

    dataset = LeRobotDataset(repo_id, root=dataset_root)
    views = list(dataset.meta.camera_keys)
    episodes = dataset.meta.episodes
    first_per_task: dict[str, int] = {}
    for index in range(dataset.meta.total_episodes):
        first_per_task.setdefault(episodes[index]["tasks"][0], index)
    fig, axes = plt.subplots(
        len(first_per_task), 3 * len(views), figsize=(2.2 * 3 * len(views), 2.4 * len(first_per_task))
    )
    for row, (task, episode) in enumerate(first_per_task.items()):
        start, stop = episodes[episode]["dataset_from_index"], episodes[episode]["dataset_to_index"]
        for col, frame_index in enumerate((start, (start + stop) // 2, stop - 1)):
            item = dataset[frame_index]
            for v, key in enumerate(views):
                ax = axes[row, col * len(views) + v]
                ax.imshow(item[key].permute(1, 2, 0).numpy())
                ax.set_title(f"ep {episode} t={frame_index - start} {key.split('.')[-1]}", fontsize=7)
                ax.axis("off")
        axes[row, 0].text(0, -30, task, fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    print(f"wrote {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out-dir", type=Path, default=Path("outputs/kitchen"))
    parser.add_argument("--dataset-root", type=Path, default=None)
    parser.add_argument("--repo-id", default="local/kitchen")
    args = parser.parse_args()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    draw_boxes(args.out_dir / "boxes.png")
    if args.dataset_root is not None:
        draw_frame_grid(args.dataset_root, args.repo_id, args.out_dir / "frame_grid.png")


if __name__ == "__main__":
    main()
