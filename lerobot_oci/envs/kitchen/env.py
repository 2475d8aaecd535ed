"""`FrankaKitchenEnv`: gymnasium-robotics' Franka Kitchen as one language-conditioned task per episode, in the
raw observation form LeRobot's `lerobot-eval` expects (`pixels` per view, `agent_pos`, `task_description`,
`info["is_success"]`).

Each reset draws, from the seed, the task (in `all` mode), where the kitchen stands relative to the robot
(`layout_noise`, metres) and where the gripper starts: in a region in front of the task's handle, as R3M's
kitchen did, so that the paper's ~50-step horizon is enough.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from lerobot_oci.envs.kitchen.cameras import CAMERA_VIEWS, CameraView, resolve_camera_views
from lerobot_oci.envs.kitchen.constants import ARM_JOINTS, KITCHEN_FPS, START_NOISE
from lerobot_oci.envs.kitchen.kinematics import ArmKinematics, grasp_pose
from lerobot_oci.envs.kitchen.scene import SceneCamera, make_fast, subtree_geoms
from lerobot_oci.envs.kitchen.state import ENV_STATE_DIM, KitchenSceneState
from lerobot_oci.envs.kitchen.tasks import ROBOT_BODIES, KitchenTask, resolve_tasks
from lerobot_oci.instruction import ROBOT_NAME

KITCHEN_ROOT_BODY = "desk"
KETTLE_JOINT = "kettle"
START_BACKOFF = 0.08
START_CENTRING = 0.05
# The hinged door's handle and the opened microwave door are at the edge of the arm's reach: the kitchen moves
# by up to `layout_noise` towards the robot and to its right, but by at most these (metres) away and to the left.
LAYOUT_MAX_FARTHER = 0.02
LAYOUT_MAX_LEFT = 0.02


class FrankaKitchenEnv(gym.Env):
    """One Kitchen task per episode, rendered from named free cameras, with strict per-task success."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": KITCHEN_FPS}

    def __init__(
        self,
        task: str = "microwave",
        camera_views: str | list[str] = "left,right",
        image_size: int = 128,
        episode_length: int | None = None,
        layout_noise: float = 0.0,
        start_noise: float = START_NOISE,
        render_mode: str = "rgb_array",
    ):
        from gymnasium_robotics.envs.franka_kitchen.kitchen_env import KitchenEnv

        self.tasks = resolve_tasks(task)
        self.view_names = resolve_camera_views(camera_views)
        if layout_noise < 0 or start_noise < 0:
            raise ValueError("layout_noise and start_noise are distances in metres and cannot be negative")
        self.layout_noise, self.start_noise = float(layout_noise), float(start_noise)
        self.image_size = int(image_size)
        self.render_mode = render_mode
        # gymnasium-robotics' env only builds the robot-in-kitchen model and its start state; tasks are ours.
        self._kitchen = KitchenEnv(tasks_to_complete=["microwave"])
        self._robot = self._kitchen.robot_env
        self.model, self.data = self._robot.model, self._robot.data
        make_fast(self.model, self.image_size, self.image_size)
        self._cameras: dict[str, SceneCamera] = {}
        self._task_geoms = {task.name: subtree_geoms(self.model, task.object_bodies) for task in self.tasks}
        self._robot_geoms = subtree_geoms(self.model, ROBOT_BODIES)
        self.kinematics = ArmKinematics(self.model)
        self._init_qpos = np.array(self._robot.init_qpos, copy=True)
        self._kitchen_home = self.model.body(KITCHEN_ROOT_BODY).pos.copy()
        self._kettle_adr = int(self.model.jnt_qposadr[self.model.joint(KETTLE_JOINT).id])
        self.episode_length = episode_length
        self._max_episode_steps = episode_length or max(t.max_episode_steps for t in self.tasks)
        self.kitchen_offset = np.zeros(3)
        self.current_task: KitchenTask = self.tasks[0]
        self._steps = 0
        self._observed_frame: np.ndarray | None = None  # the first view as the last observation rendered it

        image = spaces.Box(0, 255, (self.image_size, self.image_size, 3), dtype=np.uint8)
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Dict({name: image for name in self.view_names}),
                "agent_pos": spaces.Box(-np.inf, np.inf, (ARM_JOINTS,), dtype=np.float32),
                "environment_state": spaces.Box(-np.inf, np.inf, (ENV_STATE_DIM,), dtype=np.float64),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (ARM_JOINTS,), dtype=np.float32)

    @property
    def task(self) -> str:
        """This episode's task name (one of `TASKS`)."""
        return self.current_task.name

    @property
    def task_description(self) -> str:
        """The plain instruction of this episode's task (what `lerobot-eval` passes on as `task`)."""
        return self.current_task.instruction

    @property
    def horizon(self) -> int:
        """This episode's step limit: `episode_length` if given, else the task's own (see `tasks.py`)."""
        return self.episode_length or self.current_task.max_episode_steps

    def joint_position(self) -> float:
        """Position of the current task's joint (radians or metres)."""
        joint = self.model.joint(self.current_task.joint)
        return float(self.data.qpos[self.model.jnt_qposadr[joint.id]])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._robot.reset(seed=int(self.np_random.integers(2**31)))
        options = options or {}
        self.current_task = resolve_tasks(options["task"])[0] if "task" in options else self._draw_task()
        noise = self.layout_noise
        low = [-min(noise, LAYOUT_MAX_LEFT), -noise]
        self._place_kitchen(self.np_random.uniform(low, [noise, min(noise, LAYOUT_MAX_FARTHER)]))
        self._place_arm()
        self._steps = 0
        obs = self._observation(self._robot._get_obs())
        return obs, self._info(success=False)

    def step(self, action: np.ndarray):
        robot_obs, _, _, _, _ = self._robot.step(np.asarray(action, dtype=np.float64))
        self._steps += 1
        success = self.current_task.is_success(self.joint_position())
        truncated = self._steps >= self.horizon and not success
        return self._observation(robot_obs), float(success), success, truncated, self._info(success)

    def render_views(self) -> dict[str, np.ndarray]:
        """The current scene from every configured view (what `pixels` holds)."""
        return {name: self._camera(name).render(self.data) for name in self.view_names}

    def render(self) -> np.ndarray:
        """The first view, for `lerobot-eval`'s videos: the frame the last observation already rendered, if
        the scene has not changed since (lerobot-eval calls this right after every reset and step, and a
        second render of the same state would double the cost of the episodes it films)."""
        if self._observed_frame is not None:
            return self._observed_frame
        return self._camera(self.view_names[0]).render(self.data)

    def object_boxes(self, view: str) -> dict[str, np.ndarray]:
        """Ground-truth boxes in `view` of the task's object and of the robot arm, keyed by their names."""
        camera = self._camera(view)
        return {name: camera.geom_box(self.model, self.data, geoms) for name, geoms in self._boxed_geoms().items()}

    def scene_boxes(self, view: str) -> dict[str, np.ndarray]:
        """Boxes in `view` of every task object this env knows (not only this episode's) and of the robot arm:
        what referring-detection data needs, distractors included."""
        camera = self._camera(view)
        geoms = {task.object_name: self._task_geoms[task.name] for task in self.tasks}
        geoms[ROBOT_NAME] = self._robot_geoms
        return {name: camera.geom_box(self.model, self.data, ids) for name, ids in geoms.items()}

    def segmentation_boxes(self, view: str) -> dict[str, np.ndarray | None]:
        """The same boxes read from a segmentation render (occlusion-aware), to check the projection against."""
        camera = self._camera(view)
        seg = camera.segmentation(self.data)
        return {name: camera.mask_box(seg, geoms) for name, geoms in self._boxed_geoms().items()}

    def set_camera_view(self, name: str, view: CameraView) -> None:
        """Render (and box) the named view from `view` instead of its fixed pose, e.g. a jittered one."""
        self._camera(name).set_view(view)
        self._observed_frame = None

    def scene_state(self) -> KitchenSceneState:
        """The simulator state the boxes follow from (what `environment_state` carries)."""
        return KitchenSceneState(self.data.qpos.copy(), self.kitchen_offset.copy(), self.current_task.name)

    def restore(self, state: KitchenSceneState) -> None:
        """Put the scene (task, kitchen placement, every joint) into `state`, as at the frame it was read."""
        if state.task not in self._task_geoms:
            raise ValueError(f"this env was built for tasks {sorted(self._task_geoms)}, not {state.task!r}")
        self.current_task = resolve_tasks(state.task)[0]
        self._place_kitchen(state.kitchen_offset[:2])
        self.data.qpos[:] = state.qpos
        mujoco.mj_forward(self.model, self.data)
        self._observed_frame = None

    def close(self) -> None:
        for camera in self._cameras.values():
            camera.close()
        self._cameras.clear()
        self._robot.close()

    def _draw_task(self) -> KitchenTask:
        return self.tasks[int(self.np_random.integers(len(self.tasks)))]

    def _place_kitchen(self, offset_xy: np.ndarray) -> None:
        """Move the kitchen (everything but the robot) by `offset_xy` in the floor plane."""
        self.kitchen_offset = np.array([offset_xy[0], offset_xy[1], 0.0])
        self.model.body(KITCHEN_ROOT_BODY).pos[:] = self._kitchen_home + self.kitchen_offset
        qpos = self._init_qpos.copy()
        qpos[self._kettle_adr : self._kettle_adr + 3] += self.kitchen_offset
        self.data.qpos[:] = qpos
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def _place_arm(self) -> None:
        """Start the gripper, open, at a random point in front of the task's handle, oriented to grasp it.

        The posture is solved first for the region's centre (pulled to the middle of the joint ranges), then for
        the drawn point from there, so every start lies on the same, well-conditioned IK branch."""
        task = self.current_task
        handle, rotation = grasp_pose(self.model, self.data, task)
        centre = handle - (task.approach_distance + START_BACKOFF) * rotation[:, 2]
        q_centre = self.kinematics.solve(self.data, centre, rotation, iterations=400, centre_gain=START_CENTRING)
        target = centre + self.np_random.uniform(-1, 1, 3) * self.start_noise
        q = self.kinematics.solve(self.data, target, rotation, q_start=q_centre)
        self.data.qpos[:ARM_JOINTS] = q
        self.data.qpos[7:9] = 0.04  # the two finger joints after the 7 arm joints: 4 cm each is the hand fully open
        self._robot.set_state(self.data.qpos.copy(), np.zeros(self.model.nv))

    def _observation(self, robot_obs: np.ndarray) -> dict[str, Any]:
        views = self.render_views()
        self._observed_frame = views[self.view_names[0]]
        return {
            "pixels": views,
            "agent_pos": robot_obs[:ARM_JOINTS].astype(np.float32),
            "environment_state": self.scene_state().to_vector(),
        }

    def _info(self, success: bool) -> dict[str, Any]:
        return {"is_success": success, "task": self.current_task.name, "joint_position": self.joint_position()}

    def _camera(self, name: str) -> SceneCamera:
        if name not in self._cameras:
            self._cameras[name] = SceneCamera(self.model, CAMERA_VIEWS[name], self.image_size, self.image_size)
        return self._cameras[name]

    def _boxed_geoms(self) -> dict[str, np.ndarray]:
        """The geoms of this episode's task object and of the robot arm, by name."""
        return {self.current_task.object_name: self._task_geoms[self.current_task.name], ROBOT_NAME: self._robot_geoms}
