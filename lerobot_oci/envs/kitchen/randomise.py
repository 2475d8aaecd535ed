"""Scene randomisation for MLLM training data: camera poses, lighting, the kitchen objects' joint states and the
distractor kettle's position, drawn per scene so a learned MLLM reads positions from pixels rather than memorising
a few fixed pictures. The policy's env never uses it: its cameras stay fixed to the robot.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from lerobot_oci.envs.kitchen.cameras import CAMERA_VIEWS, CameraView

if TYPE_CHECKING:  # the settings import no simulator, so data and CLI modules can name them cheaply
    from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv

OBJECT_JOINTS = ("knob_Joint_1", "knob_Joint_2", "knob_Joint_3", "knob_Joint_4", "light_switch", "slide_cabinet",
                 "left_hinge_cabinet", "right_hinge_cabinet", "microwave")  # fmt: skip
KETTLE_JOINT = "kettle"


@dataclass(frozen=True)
class SceneRandomisation:
    """How far each factor is drawn from the fixed scene; `strength` scales them all (0 = the fixed scene).

    Cameras move by up to `azimuth` / `elevation` degrees, `distance` metres along the view and `lookat` metres per
    axis; lights scale by up to ±`lighting`; each object joint moves to up to `object_states` of its range from
    closed; the kettle shifts by up to `kettle_shift` metres in the floor plane."""

    strength: float = 1.0
    azimuth: float = 6.0
    elevation: float = 4.0
    distance: float = 0.15
    lookat: float = 0.05
    lighting: float = 0.4
    object_states: float = 0.3
    kettle_shift: float = 0.05


class SceneRandomiser:
    """Applies a fresh draw after each `env.reset`, always from the env's original lights and named views."""

    def __init__(self, env: FrankaKitchenEnv, settings: SceneRandomisation):
        self.env, self.settings = env, settings
        model = env.model
        self._diffuse, self._ambient = model.light_diffuse.copy(), model.light_ambient.copy()
        self._joints = [
            (model.jnt_qposadr[model.joint(n).id], model.jnt_range[model.joint(n).id]) for n in OBJECT_JOINTS
        ]
        self._kettle = model.jnt_qposadr[model.joint(KETTLE_JOINT).id]

    def apply(self, rng: np.random.Generator) -> dict:
        """Draw and apply one scene; returns what was drawn (for the data's records)."""
        import mujoco

        s, k = self.settings, self.settings.strength
        model, data = self.env.model, self.env.data
        views = {}
        for name, view in CAMERA_VIEWS.items():
            jittered = _jitter(view, rng, k, s)
            self.env.set_camera_view(name, jittered)
            views[name] = {"azimuth": jittered.azimuth, "elevation": jittered.elevation,
                           "distance": jittered.distance, "lookat": list(jittered.lookat)}  # fmt: skip
        scale = 1 + rng.uniform(-1, 1) * s.lighting * k
        model.light_diffuse[:] = np.clip(self._diffuse * scale, 0, 1)
        model.light_ambient[:] = np.clip(self._ambient + rng.uniform(0, 0.15 * k), 0, 1)
        for address, (low, high) in self._joints:
            closed, opened = (high, low) if abs(low) > abs(high) else (low, high)
            data.qpos[address] = closed + rng.uniform(0, s.object_states * k) * (opened - closed)
        data.qpos[self._kettle : self._kettle + 2] += rng.uniform(-1, 1, 2) * s.kettle_shift * k
        mujoco.mj_forward(model, data)
        return {"cameras": views, "light_scale": float(scale)}


def _jitter(view: CameraView, rng: np.random.Generator, k: float, s: SceneRandomisation) -> CameraView:
    return replace(
        view,
        azimuth=view.azimuth + rng.uniform(-1, 1) * s.azimuth * k,
        elevation=view.elevation + rng.uniform(-1, 1) * s.elevation * k,
        distance=view.distance + rng.uniform(-1, 1) * s.distance * k,
        lookat=tuple(np.asarray(view.lookat) + rng.uniform(-1, 1, 3) * s.lookat * k),
    )
