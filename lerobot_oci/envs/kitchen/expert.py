"""A scripted expert for the five Kitchen tasks, used only to record demonstrations.

It reads the simulator's true state: approach the handle along the gripper's axis, close the fingers, then
follow the handle's arc (or line) with the joint as the feedback signal, so a door that lags is pulled on
rather than left behind. With `regrasp`, a handle that slips out of the fingers is grasped again: back to the
arm's posture at the pre-grasp point, then approach, insert and close as the first time (off by default, so
clean and DART-style recordings keep the episodes they had). Actions are joint-position
increments that fold in gravity compensation (`qfrc_bias` over the servo gain), because the env's position
servos have none.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from lerobot_oci.envs.kitchen.constants import ARM_JOINTS
from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv
from lerobot_oci.envs.kitchen.kinematics import axis_rotation, grasp_pose

APPROACH_STEP = 0.035
INSERT_STEP = 0.02
GRASP_TOLERANCE = 0.008
# Of the ARM_JOINTS action entries, the first 7 move the arm and the last two the fingers.
ARM_ONLY = 7
# Fully inserted yet moving less than this per step: the fingers touch the object, so close them here.
STALL = 0.002
CLOSE_STEPS = 3
FINGER_OPEN, FINGER_CLOSED = 0.04, 0.0
EMPTY_GRIP = 0.005
"""A finger joint (metres from closed) below this holds nothing: in the recorded demonstrations every handle and knob
keeps it at 8 mm or more while the expert closes on it (the hinged cabinet's bar; the burner's knob 3 cm), so
fingers closed further than this have let the handle slip out of them."""
# Back at the pre-grasp posture once no arm joint is further than this from it (radians).
RETREAT_TOLERANCE = 0.05
# A DART-style slip (`rollout(slip_rate=...)`): the arm is pushed by this much (norm over its 7 action entries)
# for SLIP_STEPS steps, starting at a follow step drawn from SLIP_WINDOW, while it holds the handle.
SLIP_PUSH = 1.5
SLIP_STEPS = 4
SLIP_WINDOW = (2, 12)
# How far ahead of the joint's current position each step aims (radians, or metres for the slide door), and
# how much of the handle's turn the gripper turns with: a round bar may turn inside the closed fingers, which
# keeps the arm away from its joint limits; a knob must be turned by the wrist.
JOINT_LEAD = {
    "slide_cabinet": 0.035,
    "hinge_cabinet": 0.2,
    "light_switch": 0.3,
    "bottom_burner": 0.15,
    "microwave": 0.09,
}
TURN_WITH_HANDLE = {
    "slide_cabinet": 0.0,
    "hinge_cabinet": 0.8,
    "light_switch": 1.0,
    "bottom_burner": 1.0,
    "microwave": 0.5,
}
# While following, how much the gripper's orientation counts against its position in the IK.
FOLLOW_ROTATION_WEIGHT = {
    "slide_cabinet": 1.0,
    "hinge_cabinet": 0.5,
    "light_switch": 0.5,
    "bottom_burner": 1.0,
    "microwave": 0.3,
}


class ScriptedExpert:
    """Closed-loop expert over a `FrankaKitchenEnv`; call `reset()` after each env reset, then `act()`."""

    def __init__(self, env: FrankaKitchenEnv, regrasp: bool = False):
        self.env = env
        self.regrasp = regrasp
        self.model, self.data = env.model, env.data
        self.gain = self.model.actuator_gainprm[:ARM_JOINTS, 0].copy()
        self.reset()

    def reset(self) -> None:
        self._start_grasp()
        self.grasp_in_site: tuple[np.ndarray, np.ndarray, float] | None = None
        self.pre_grasp_posture: np.ndarray | None = None
        self.regrasps = 0

    def _start_grasp(self) -> None:
        self.phase = "approach"
        self.close_steps = 0
        self.inserted = 0.0
        self.last_position: np.ndarray | None = None

    def act(self) -> np.ndarray:
        task = self.env.current_task
        if self.regrasp and self.phase == "follow" and finger_opening(self.data) < EMPTY_GRIP:
            self._start_grasp()
            self.phase = "retreat"
            self.regrasps += 1
        if self.phase == "retreat":
            # Back in joint space: a Cartesian approach from wherever the handle was lost can land the IK on
            # another branch, one whose wrist runs into the light-switch panel above the burner knobs.
            arm = self.data.qpos[:ARM_ONLY]
            if np.max(np.abs(arm - self.pre_grasp_posture)) >= RETREAT_TOLERANCE:
                return self._action(np.concatenate([self.pre_grasp_posture, [FINGER_OPEN, FINGER_OPEN]]))
            self.phase = "approach"
        position, rotation = self.env.kinematics.pose(self.data)
        if self.grasp_in_site is None:
            handle, grasp_rotation = grasp_pose(self.model, self.data, task)
        else:
            # A re-grasp holds the handle where the first grasp did, turned with it as the follow would be, so
            # the wrist grips a turned knob the same way and has the rest of its range for the rest of the turn.
            handle, grasp_rotation = self._follow(0.0)
        pre = pre_line(handle, grasp_rotation, task.approach_distance)
        fingers = FINGER_OPEN
        if self.phase == "approach":
            target_pos, target_rot = _step_towards(position, pre, APPROACH_STEP), grasp_rotation
            if np.linalg.norm(position - pre) < GRASP_TOLERANCE:
                self.phase = "insert"
                if self.pre_grasp_posture is None:
                    self.pre_grasp_posture = self.data.qpos[:ARM_ONLY].copy()
        if self.phase == "insert":
            self.inserted = min(task.approach_distance, self.inserted + INSERT_STEP)
            target_pos, target_rot = (
                pre_line(handle, grasp_rotation, task.approach_distance - self.inserted),
                grasp_rotation,
            )
            stalled = self.last_position is not None and np.linalg.norm(position - self.last_position) < STALL
            at_handle = np.linalg.norm(position - handle) < GRASP_TOLERANCE
            if at_handle or (self.inserted == task.approach_distance and stalled):
                self.phase = "close"
        if self.phase == "close":
            target_pos, target_rot, fingers = handle, grasp_rotation, FINGER_CLOSED
            self.close_steps += 1
            if self.close_steps >= CLOSE_STEPS:
                self.phase = "follow"
                if self.grasp_in_site is None:
                    self.grasp_in_site = self._grasp_in_site(position, rotation)
        if self.phase == "follow":
            target_pos, target_rot = self._follow(JOINT_LEAD[task.name])
            fingers = FINGER_CLOSED
        self.last_position = position
        weight = FOLLOW_ROTATION_WEIGHT[task.name] if self.phase == "follow" else 1.0
        q_target = self.env.kinematics.solve(self.data, target_pos, target_rot, rotation_weight=weight)
        q_target[7:9] = fingers
        return self._action(q_target)

    def _grasp_in_site(self, position: np.ndarray, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """The gripper's position in the handle site's frame, its rotation and the joint position at the grasp."""
        site = self.data.site(self.env.current_task.handle_site)
        return site.xmat.reshape(3, 3).T @ (position - site.xpos), rotation, self.env.joint_position()

    def _follow(self, lead: float) -> tuple[np.ndarray, np.ndarray]:
        """Where the gripper must be once the task's joint has moved `lead` further in its opening direction."""
        task = self.env.current_task
        joint = self.model.joint(task.joint)
        delta = lead * np.sign(task.success_threshold)
        site = self.data.site(task.handle_site)
        site_pos, site_rot = site.xpos.copy(), site.xmat.reshape(3, 3).copy()
        axis = self.data.xaxis[joint.id]
        offset, grasp_rotation, grasp_joint = self.grasp_in_site
        if self.model.jnt_type[joint.id] == mujoco.mjtJoint.mjJNT_SLIDE:
            return site_pos + delta * axis + site_rot @ offset, grasp_rotation
        turn = axis_rotation(axis, delta)
        anchor = self.data.xanchor[joint.id]
        site_pos, site_rot = anchor + turn @ (site_pos - anchor), turn @ site_rot
        turned = TURN_WITH_HANDLE[task.name] * (self.env.joint_position() + delta - grasp_joint)
        return site_pos + site_rot @ offset, axis_rotation(axis, turned) @ grasp_rotation

    def _action(self, q_target: np.ndarray) -> np.ndarray:
        """Joint-position increment the env turns into this servo target, with gravity folded in."""
        robot = self.env._robot
        ctrl = q_target + self.data.qfrc_bias[:ARM_JOINTS] / self.gain
        scale = robot.act_rng[:ARM_JOINTS] * robot.dt
        return np.clip((ctrl - robot._last_robot_qpos[:ARM_JOINTS]) / scale, -1.0, 1.0).astype(np.float32)


def finger_opening(data: mujoco.MjData) -> float:
    """The first finger joint's position (metres; 0.04 is open, 0 closed)."""
    return float(data.qpos[ARM_ONLY])


def _step_towards(position: np.ndarray, goal: np.ndarray, max_step: float) -> np.ndarray:
    delta = goal - position
    norm = np.linalg.norm(delta)
    return goal if norm <= max_step else position + delta * (max_step / norm)


def pre_line(handle: np.ndarray, rotation: np.ndarray, distance: float) -> np.ndarray:
    """The point `distance` metres back from the handle along the gripper's approach axis."""
    return handle - distance * rotation[:, 2]


def rollout(
    env: FrankaKitchenEnv,
    expert: ScriptedExpert,
    seed: int,
    task: str | None = None,
    on_step: Callable[[dict[str, Any], np.ndarray], None] | None = None,
    action_noise: float = 0.0,
    slip_rate: float = 0.0,
    horizon: int | None = None,
) -> tuple[bool, int]:
    """Run one expert episode from `reset(seed)`; `on_step(observation, action)` sees every acted-on frame.
    Returns whether it succeeded (strictly) and how many steps it took.

    With `action_noise` > 0 the env executes the expert's arm action plus Gaussian noise of that standard
    deviation (action units, seeded by `seed`) while `on_step` still gets the expert's own action: DART's
    recipe, so the demonstrations show the expert correcting from states a slightly wrong policy reaches.
    The fingers get no noise. With `slip_rate` > 0 that share of episodes also has the arm pushed once while it
    holds the handle (`SLIP_PUSH`, `SLIP_STEPS`), which can pull the handle out of the fingers; an expert with
    `regrasp` then grasps it again, in labels that show the recovery a policy that lost its grip needs. Such an episode
    takes longer, so `horizon` (at most the env's own) can be set above the task's for recording.
    """
    obs, _ = env.reset(seed=seed, options={"task": task} if task else None)
    expert.reset()
    limit = horizon or env.horizon
    noise = np.random.default_rng(seed)
    slip_at, push = draw_slip(seed, slip_rate)
    follow_steps, pushed = 0, 0
    for step in range(1, limit + 1):
        action = expert.act()
        if on_step is not None:
            on_step(obs, action)
        executed = action.copy()
        if action_noise > 0:
            executed[:ARM_ONLY] += noise.normal(0.0, action_noise, ARM_ONLY)
        follow_steps += expert.phase == "follow"
        # Once begun, the push lasts its steps even if the expert has already noticed the handle is gone.
        if slip_at is not None and follow_steps >= slip_at and pushed < SLIP_STEPS:
            executed[:ARM_ONLY] += push
            pushed += 1
        obs, _, terminated, truncated, _ = env.step(np.clip(executed, -1.0, 1.0))
        if terminated or truncated:
            return bool(terminated), step
    return False, limit


def draw_slip(seed: int, slip_rate: float) -> tuple[int | None, np.ndarray]:
    """Whether this episode slips (the follow step the push starts at, else None) and the push. Its own random
    stream, so an episode's action noise is the same with slips as without."""
    draws = np.random.default_rng([seed, 1])
    if slip_rate <= 0 or draws.random() >= slip_rate:
        return None, np.zeros(ARM_ONLY)
    direction = draws.normal(size=ARM_ONLY)
    return int(draws.integers(*SLIP_WINDOW)), SLIP_PUSH * direction / np.linalg.norm(direction)
