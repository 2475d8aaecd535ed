"""The `sim` backend: ground-truth boxes from the simulator, the oracle upper bound and the source of labels.

It reads the Kitchen's scene state from `environment_state` (see `envs/kitchen/state.py`), puts its own copy
of the same MuJoCo model into that state and projects the task object's and the robot's geoms through the
same camera the frame was rendered with. It has no embedding, so it pairs with `use_feature_reuse=false`.
"""

from __future__ import annotations

import numpy as np

from lerobot_oci.envs.kitchen.cameras import CAMERA_VIEWS, resolve_camera_views
from lerobot_oci.envs.kitchen.state import KitchenSceneState
from lerobot_oci.envs.kitchen.tasks import TASKS
from lerobot_oci.instruction import ROBOT_NAME, AugmentedInstruction
from lerobot_oci.mllm.base import MLLMBackend, MLLMConfigurationError


class SimulatorBackend(MLLMBackend):
    """Boxes projected from the Kitchen's scene state; the env is built lazily at the first frame's size."""

    name = "sim"

    def __init__(self, config):
        super().__init__(config)
        self._env = None

    embedding_dim = None  # the oracle projects boxes; there is no model whose states could be reused

    def augment(
        self, images: dict[str, np.ndarray], instruction: str, environment_state: np.ndarray | None = None
    ) -> AugmentedInstruction:
        if environment_state is None:
            raise MLLMConfigurationError(
                "the sim backend reads boxes from the simulator, but this frame carries no environment_state "
                "(the Kitchen env provides it; a dataset needs meta/first_environment_states.json)"
            )
        try:
            state = KitchenSceneState.from_vector(environment_state)
        except ValueError as error:  # another env's state: the oracle cannot read this env at all
            raise MLLMConfigurationError(f"the sim backend reads Kitchen scenes only: {error}") from None
        camera, image = self.camera_image(images)
        resolve_camera_views(camera)
        env = self._scene(image.shape[0], image.shape[1])
        env.restore(state)
        boxes = env.object_boxes(camera)
        task = TASKS[state.task]
        return AugmentedInstruction.from_boxes(
            instruction, {task.object_name: tuple(boxes[task.object_name])}, tuple(boxes[ROBOT_NAME])
        )

    def offload(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None

    def _scene(self, height: int, width: int):
        from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv

        if height != width:
            raise MLLMConfigurationError(f"Kitchen views are square; got a {height}x{width} frame")
        if self._env is None or self._env.image_size != height:
            self.offload()
            self._env = FrankaKitchenEnv(task="all", camera_views=list(CAMERA_VIEWS), image_size=height)
        return self._env
