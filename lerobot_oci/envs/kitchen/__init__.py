"""Franka Kitchen (gymnasium-robotics `FrankaKitchen-v1`) as the `kitchen` LeRobot env.

MuJoCo renders offscreen through EGL unless `MUJOCO_GL` says otherwise (`osmesa` works too); this must be
decided before `mujoco` is first imported, hence here.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
