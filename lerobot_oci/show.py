"""`lerobot-oci show`: an episode's first frame with each grounded box, its name and direction, and the augmented
instruction under it, as a PNG, so a user sees what the MLLM told the policy.

The answer is the dataset's stored annotation for that backend when there is one (what training used), else
the backend is asked on the spot.
"""

from __future__ import annotations

import sys
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from lerobot_oci.annotations import (
    INFO_FILE,
    AnnotationStore,
    DatasetLocation,
    annotations_dir,
    first_frame,
    open_dataset,
)
from lerobot_oci.envs.kitchen.state import read_first_environment_states
from lerobot_oci.flags import parse_flags
from lerobot_oci.instruction import ROBOT_NAME, AugmentedInstruction
from lerobot_oci.mllm import MLLMConfig, make_backend
from lerobot_oci.mllm.answers import ask_backend

TAKES_DRACCUS_FLAGS = True
ROBOT_COLOUR = "#1f77b4"
OBJECT_COLOURS = ("#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b")


@dataclass
class ShowConfig:
    """`lerobot-oci show --dataset.root=DIR --episode=0 --mllm.backend=sim --out=first_frame.png`."""

    dataset: DatasetLocation
    mllm: MLLMConfig = field(default_factory=MLLMConfig)
    episode: int = 0
    out: str = "oci_first_frame.png"

    def __post_init__(self) -> None:
        self.mllm.resolve_backend(augments=True)


def draw_augmented_frame(image: np.ndarray, augmented: AugmentedInstruction, text: str, out: str | Path) -> Path:
    """Draw the boxes (robot in blue) with 'name (direction)' labels on `image`, `text` wrapped under it."""
    height, width = image.shape[:2]
    wrapped = textwrap.fill(text, 70)
    figure = Figure(figsize=(6, 6 + 0.22 * wrapped.count("\n")))
    axis = figure.add_subplot()
    axis.imshow(image)
    axis.set_axis_off()
    # Object labels sit above their boxes, the robot's below its box, so the two rarely overlap.
    boxes = [(f"{o.name} ({o.direction})", o.box, OBJECT_COLOURS[i % len(OBJECT_COLOURS)], "bottom")
             for i, o in enumerate(augmented.objects)]  # fmt: skip
    if augmented.robot_box is not None:
        boxes.append((ROBOT_NAME, augmented.robot_box, ROBOT_COLOUR, "top"))
    for label, (x0, y0, x1, y1), colour, anchor in boxes:
        axis.add_patch(Rectangle((x0 * width, y0 * height), (x1 - x0) * width, (y1 - y0) * height,
                                 fill=False, edgecolor=colour, linewidth=2))  # fmt: skip
        axis.text(x0 * width, (y0 if anchor == "bottom" else y1) * height, label, color="white", fontsize=9,
                  va=anchor, bbox={"facecolor": colour, "alpha": 0.8, "pad": 1, "edgecolor": "none"})  # fmt: skip
    figure.text(0.5, 0.02, wrapped, ha="center", va="bottom", fontsize=8, family="monospace")
    figure.subplots_adjust(bottom=0.04 + 0.03 * (wrapped.count("\n") + 1))
    out = Path(out)
    figure.savefig(out, dpi=120)
    return out


def show_episode(config: ShowConfig) -> tuple[Path, str]:
    """Draw episode `config.episode`'s first frame and answer; returns the PNG path and the augmented text."""
    dataset = open_dataset(config.dataset.root)
    if not 0 <= config.episode < dataset.meta.total_episodes:
        last = dataset.meta.total_episodes - 1
        raise ValueError(f"episode {config.episode} is not in {config.dataset.root} (episodes 0..{last})")
    images, task = first_frame(dataset, config.episode)
    backend = make_backend(config.mllm)
    if (annotations_dir(config.dataset.root, config.mllm) / INFO_FILE).exists():
        augmented = AnnotationStore.load(config.dataset.root, config.mllm).get(config.episode, task)
    else:
        state = read_first_environment_states(config.dataset.root).get(config.episode)
        augmented, error = ask_backend(backend, images, task, state)
        if error is not None:
            print(f"show: the '{config.mllm.backend}' answer was unusable ({error}); drawing the plain instruction")
    camera, image = backend.camera_image(images)
    text = augmented.to_text()
    return draw_augmented_frame(image, augmented, f"[{camera}] {text}", config.out), text


def run(args) -> int:
    config = parse_flags(ShowConfig, args.flags, "show")
    try:
        out, text = show_episode(config)
    except (ValueError, FileNotFoundError) as error:
        print(f"show: {error}", file=sys.stderr)
        return 1
    print(f"{text}\nwrote {out}")
    return 0
