"""The LeRobot schema shared by the project's datasets (feature specs, and the writer of one episode), so
simulated and real data keep one schema."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from lerobot.datasets import LeRobotDataset


def camera_feature(shape: tuple[int, int, int], use_videos: bool = True) -> dict:
    """One camera stream, (height, width, 3) uint8 frames stored as video (or PNG images)."""
    return {
        "dtype": "video" if use_videos else "image",
        "shape": tuple(shape),
        "names": ["height", "width", "channels"],
    }


def vector_feature(names: list[str]) -> dict:
    """A float32 vector (state or action) with a name for every entry."""
    return {"dtype": "float32", "shape": (len(names),), "names": list(names)}


def add_episode(
    dataset: LeRobotDataset,
    instruction: str,
    states: np.ndarray,
    actions: np.ndarray,
    images_at: Callable[[int], dict[str, np.ndarray]],
) -> None:
    """Write one episode: frame t has every camera's image `images_at(t)[camera]` (read only when written, so
    long recordings need not fit in memory), `states[t]`, `actions[t]` and the instruction as its task."""
    for index in range(len(actions)):
        frame = {f"observation.images.{camera}": image for camera, image in images_at(index).items()}
        frame["observation.state"] = states[index]
        frame["action"] = actions[index]
        frame["task"] = instruction
        dataset.add_frame(frame)
    dataset.save_episode()
