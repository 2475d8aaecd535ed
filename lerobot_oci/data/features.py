"""LeRobot feature specs shared by the project's datasets, so simulated and real data keep one schema."""

from __future__ import annotations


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
