"""`KitchenEnvConfig`: the `kitchen` env type for `lerobot-eval --env.type=kitchen` and `lerobot-train`.

Importing this module registers it; it imports no simulator, so registering costs nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.envs.utils import freeze_after_episode_end
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from lerobot_oci.envs.kitchen.cameras import resolve_camera_views
from lerobot_oci.envs.kitchen.constants import ARM_JOINTS, KITCHEN_FPS, START_NOISE
from lerobot_oci.envs.kitchen.tasks import resolve_tasks
from lerobot_oci.envs.lazy_vector_env import LazyVectorEnv
from lerobot_oci.flags import FlagError, checked


@EnvConfig.register_subclass("kitchen")
@dataclass
class KitchenEnvConfig(EnvConfig):
    """`task`: one of the five task names, a comma-separated list or `all` (the task is drawn per episode);
    `split_tasks`: one vector env per task instead, so `lerobot-eval` runs `n_episodes` of each and reports each
    task in `eval_info.json`; `camera_views`: which of the named views to render; `layout_noise`: how far
    (metres) the kitchen moves per episode (to the right or towards the robot; to the left or away by at most
    2 cm, the arm's reach)."""

    task: str = "microwave"
    split_tasks: bool = False
    fps: int = KITCHEN_FPS
    episode_length: int | None = None
    camera_views: str = "left,right"
    image_size: int = 128
    layout_noise: float = 0.0
    start_noise: float = START_NOISE
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        checked("env.task", resolve_tasks, self.task)
        views = checked("env.camera_views", resolve_camera_views, self.camera_views)
        if self.image_size < 1:
            raise FlagError("env.image_size", f"is {self.image_size}; give the square views' size in pixels, e.g. 128")
        for flag, value in (("layout_noise", self.layout_noise), ("start_noise", self.start_noise)):
            if value < 0:
                raise FlagError(f"env.{flag}", f"is {value}; a distance in metres cannot be negative (0 turns it off)")
        if self.episode_length is not None and self.episode_length < 1:
            raise FlagError("env.episode_length", f"is {self.episode_length}; give at least 1 step, or leave it out")
        if self.fps < 1:
            raise FlagError("env.fps", f"is {self.fps}; the Kitchen steps at {KITCHEN_FPS} frames per second")
        self.features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ARM_JOINTS,))}
        self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(ARM_JOINTS,))
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE}
        for view in views:
            shape = (self.image_size, self.image_size, 3)
            self.features[f"pixels/{view}"] = PolicyFeature(type=FeatureType.VISUAL, shape=shape)
            self.features_map[f"pixels/{view}"] = f"{OBS_IMAGES}.{view}"

    @property
    def gym_kwargs(self) -> dict:
        return {
            "task": self.task,
            "camera_views": self.camera_views,
            "image_size": self.image_size,
            "episode_length": self.episode_length,
            "layout_noise": self.layout_noise,
            "start_noise": self.start_noise,
        }

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, LazyVectorEnv]]:
        """One vector env for the configured task (or for `all`, each sub-env drawing its task per episode), or
        with `split_tasks` one per task, keyed by the task's name as LeRobot's multi-task suites are.

        Each is built on first use (`LazyVectorEnv`), so `lerobot-eval`, which runs the tasks one after another,
        holds one task's simulators at a time. Sub-envs freeze once their episode ends (LeRobot's
        `FreezeAfterEpisodeEnd`), as LeRobot's own benchmarks do: `lerobot-eval` steps a batch until its slowest
        episode ends, and a frozen sub-env neither simulates nor starts an autoreset episode that would ask the
        MLLM again for nothing."""
        if self.split_tasks:
            names = [task.name for task in resolve_tasks(self.task)]
            return {
                name: {0: self._vector_env({**self.gym_kwargs, "task": name}, n_envs, use_async_envs)} for name in names
            }
        return {self.type: {0: self._vector_env(self.gym_kwargs, n_envs, use_async_envs)}}

    @staticmethod
    def _vector_env(kwargs: dict, n_envs: int, use_async_envs: bool) -> LazyVectorEnv:
        return LazyVectorEnv(partial(_build_vector_env, kwargs, n_envs, use_async_envs), n_envs)


def _build_vector_env(kwargs: dict, n_envs: int, use_async_envs: bool) -> gym.vector.VectorEnv:
    from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv

    make_one = freeze_after_episode_end(partial(FrankaKitchenEnv, **kwargs))
    if use_async_envs and n_envs > 1:
        return gym.vector.AsyncVectorEnv(
            [make_one] * n_envs, context="forkserver", autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
        )
    return gym.vector.SyncVectorEnv([make_one] * n_envs, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
