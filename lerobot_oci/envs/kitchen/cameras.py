"""The named camera views of the Kitchen: free cameras fixed relative to the robot's base (which never moves), so
moving the kitchen moves the objects in the picture while the robot stays put, as with mounted cameras."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass


@dataclass(frozen=True)
class CameraView:
    """A free camera looking at the kitchen: MuJoCo's orbit parameters, in degrees and metres."""

    azimuth: float
    elevation: float
    distance: float
    lookat: tuple[float, float, float]


CAMERA_VIEWS: dict[str, CameraView] = {
    "left": CameraView(azimuth=60.0, elevation=-30.0, distance=2.6, lookat=(-0.45, 0.55, 2.1)),
    "right": CameraView(azimuth=105.0, elevation=-30.0, distance=2.8, lookat=(-0.1, 0.6, 2.2)),
}


def resolve_camera_views(spec: str | Iterable[str]) -> list[str]:
    """A comma-separated string or a sequence of view names, each checked against `CAMERA_VIEWS`."""
    names = [n.strip() for n in (spec.split(",") if isinstance(spec, str) else spec) if n.strip()]
    if not names:
        raise ValueError(f"no camera view given; choose some of {sorted(CAMERA_VIEWS)}")
    unknown = [name for name in names if name not in CAMERA_VIEWS]
    if unknown:
        raise ValueError(f"unknown camera view(s) {unknown}; choose some of {sorted(CAMERA_VIEWS)}")
    return names
