"""Scene facts of the Kitchen: fast offscreen rendering of the named views, and object boxes in them (projected
from the geoms' bounding boxes, or read from a segmentation render)."""

from __future__ import annotations

from collections.abc import Iterable

import mujoco
import numpy as np

from lerobot_oci.envs.kitchen.cameras import CameraView
from lerobot_oci.envs.kitchen.offscreen import OffscreenCamera

BOX_DECIMALS = 3


def mjv_camera(view: CameraView) -> mujoco.MjvCamera:
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.azimuth, camera.elevation, camera.distance = view.azimuth, view.elevation, view.distance
    camera.lookat[:] = view.lookat
    return camera


def make_fast(model: mujoco.MjModel, width: int, height: int) -> None:
    """Turn off what makes CPU rendering slow (shadows, reflections, multisampling): ~500 ms a frame → ~20 ms."""
    model.vis.quality.offsamples = 0
    model.vis.quality.shadowsize = 0
    model.vis.global_.offwidth = width
    model.vis.global_.offheight = height


def subtree_geoms(model: mujoco.MjModel, root_bodies: Iterable[str]) -> np.ndarray:
    """Ids of the visible geoms on the given bodies and everything attached below them."""
    roots = {model.body(name).id for name in root_bodies}
    bodies = set()
    for body in range(model.nbody):
        ancestor = body
        while ancestor != 0 and ancestor not in roots:
            ancestor = model.body_parentid[ancestor]
        if ancestor in roots:
            bodies.add(body)
    geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] in bodies and model.geom_rgba[g, 3] > 0]
    if not geoms:
        raise ValueError(f"bodies {list(root_bodies)} have no visible geom")
    return np.asarray(geoms)


class SceneCamera:
    """Renders one view and projects world points into it, with the exact camera MuJoCo renders with."""

    def __init__(self, model: mujoco.MjModel, view: CameraView, width: int, height: int):
        self.view = view
        self.width, self.height = width, height
        self.offscreen = OffscreenCamera(model, width=width, height=height)
        self.camera = mjv_camera(view)
        self.fovy = float(model.vis.global_.fovy)

    def set_view(self, view: CameraView) -> None:
        """Move the camera; renders and projections both follow, so boxes stay exact."""
        self.view = view
        self.camera = mjv_camera(view)

    def render(self, data: mujoco.MjData) -> np.ndarray:
        return self.offscreen.render(data, self.camera)

    def segmentation(self, data: mujoco.MjData) -> np.ndarray:
        """Geom id of every pixel (-1 for background), occlusion-aware."""
        return self.offscreen.segmentation(data, self.camera)

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) → normalised image coordinates (N, 2), x right and y down, in [0, 1] if visible."""
        view = self.view
        azimuth, elevation = np.deg2rad(view.azimuth), np.deg2rad(view.elevation)
        forward = np.array(
            [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
        )
        position = np.asarray(view.lookat) - view.distance * forward
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        rel = points - position
        depth = rel @ forward
        half_height = np.tan(np.deg2rad(self.fovy) / 2)
        half_width = half_height * self.width / self.height
        x = (rel @ right) / depth / half_width
        y = (rel @ up) / depth / half_height
        return np.stack([(x + 1) / 2, (1 - y) / 2], axis=1)

    def geom_box(self, model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray) -> np.ndarray:
        """[xmin, ymin, xmax, ymax] of the projected corners of the geoms' bounding boxes, clipped to the image."""
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
        corners = []
        for geom in geoms:
            centre, half = model.geom_aabb[geom, :3], model.geom_aabb[geom, 3:]
            local = centre + signs * half
            corners.append(data.geom_xpos[geom] + local @ data.geom_xmat[geom].reshape(3, 3).T)
        uv = self.project(np.concatenate(corners))
        box = np.concatenate([uv.min(axis=0), uv.max(axis=0)])
        return np.round(np.clip(box, 0.0, 1.0), BOX_DECIMALS)

    def mask_box(self, segmentation: np.ndarray, geoms: np.ndarray) -> np.ndarray | None:
        """The box of the pixels the geoms cover in a segmentation, normalised; None when none is visible."""
        rows, cols = np.nonzero(np.isin(segmentation, geoms))
        if rows.size == 0:
            return None
        box = [cols.min() / self.width, rows.min() / self.height, (cols.max() + 1) / self.width]
        return np.round(np.array([*box, (rows.max() + 1) / self.height]), BOX_DECIMALS)

    def close(self) -> None:
        self.offscreen.close()
