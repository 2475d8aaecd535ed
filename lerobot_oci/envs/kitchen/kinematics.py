"""Arm kinematics for the scripted expert and for placing the arm: damped least-squares IK on the
`end_effector` site, and the gripper pose that grasps a task's handle."""

from __future__ import annotations

import mujoco
import numpy as np

from lerobot_oci.envs.kitchen.tasks import KitchenTask

END_EFFECTOR_SITE = "end_effector"
ARM_DOF = 7
DAMPING = 1e-2
# Gripper pointing forward (+y), fingers opening along world x, hand's x axis up: the pose at the keyframe.
FORWARD_GRASP = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def yaw_rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix of `angle` radians about the unit `axis` (Rodrigues)."""
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def rotation_error(current: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Axis-angle vector (world frame) that turns `current` into `target`."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (target @ current.T).flatten())
    vel = np.zeros(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


def grasp_pose(model: mujoco.MjModel, data: mujoco.MjData, task: KitchenTask) -> tuple[np.ndarray, np.ndarray]:
    """Where the end effector must be, and how it must be turned, to hold the task's handle now."""
    site = data.site(task.handle_site)
    tilt = axis_rotation(np.array([1.0, 0.0, 0.0]), task.approach_pitch)
    rotation = yaw_rotation(task.approach_yaw) @ tilt @ FORWARD_GRASP
    position = site.xpos + site.xmat.reshape(3, 3) @ np.asarray(task.grasp_offset)
    return position, rotation


class ArmKinematics:
    """IK for the seven arm joints on a private copy of the simulation data (the real data is never touched)."""

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self.scratch = mujoco.MjData(model)
        self.site = model.site(END_EFFECTOR_SITE).id
        self.lower = model.jnt_range[:ARM_DOF, 0]
        self.upper = model.jnt_range[:ARM_DOF, 1]
        self.middle = (self.lower + self.upper) / 2

    def pose(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        return data.site_xpos[self.site].copy(), data.site_xmat[self.site].reshape(3, 3).copy()

    def solve(
        self,
        data: mujoco.MjData,
        position: np.ndarray,
        rotation: np.ndarray,
        q_start: np.ndarray | None = None,
        iterations: int = 200,
        tolerance: float = 1e-4,
        max_step: float = 0.2,
        rotation_weight: float = 1.0,
        centre_gain: float = 0.0,
    ) -> np.ndarray:
        """Arm joint positions (9: seven arm joints, fingers as in `data`) that put the end effector at the pose;
        a `rotation_weight` below 1 trades the orientation for the position when both cannot be had, and a
        `centre_gain` above 0 pulls the joints towards the middle of their ranges in the Jacobian's null space
        (for a fresh posture far from the limits, not for small corrections)."""
        scratch = self.scratch
        scratch.qpos[:] = data.qpos
        if q_start is not None:
            scratch.qpos[:ARM_DOF] = q_start[:ARM_DOF]
        jac_pos, jac_rot = np.zeros((3, self.model.nv)), np.zeros((3, self.model.nv))
        for _ in range(iterations):
            mujoco.mj_kinematics(self.model, scratch)
            mujoco.mj_comPos(self.model, scratch)
            current_pos, current_rot = self.pose(scratch)
            error = np.concatenate([position - current_pos, rotation_weight * rotation_error(current_rot, rotation)])
            if np.linalg.norm(error) < tolerance:
                break
            mujoco.mj_jacSite(self.model, scratch, jac_pos, jac_rot, self.site)
            jac = np.vstack([jac_pos, rotation_weight * jac_rot])[:, :ARM_DOF]
            pseudo_inverse = jac.T @ np.linalg.inv(jac @ jac.T + DAMPING**2 * np.eye(6))
            centring = centre_gain * (self.middle - scratch.qpos[:ARM_DOF])
            dq = pseudo_inverse @ error + (np.eye(ARM_DOF) - pseudo_inverse @ jac) @ centring
            norm = np.linalg.norm(dq)
            if norm > max_step:
                dq *= max_step / norm
            scratch.qpos[:ARM_DOF] = np.clip(scratch.qpos[:ARM_DOF] + dq, self.lower, self.upper)
        return scratch.qpos[:9].copy()
