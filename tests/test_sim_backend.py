"""The `sim` backend: the Kitchen's scene state in `environment_state`, restored in another copy of the model,
gives the same boxes the env projects, in the paper's augmented form."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv
from lerobot_oci.envs.kitchen.state import ENV_STATE_DIM, KitchenSceneState
from lerobot_oci.envs.kitchen.tasks import ROBOT_NAME, TASKS
from lerobot_oci.instruction import AugmentedInstruction, relative_direction
from lerobot_oci.mllm import MLLMConfig, make_backend


@pytest.fixture(scope="module")
def env():
    env = FrankaKitchenEnv(task="all", image_size=64, layout_noise=0.05)
    yield env
    env.close()


def test_environment_state_round_trips_and_restores_the_scene(env):
    obs, _ = env.reset(seed=4, options={"task": "hinge_cabinet"})
    state = KitchenSceneState.from_vector(obs["environment_state"])
    assert state.task == "hinge_cabinet" and obs["environment_state"].shape == (ENV_STATE_DIM,)
    np.testing.assert_array_equal(state.kitchen_offset, env.kitchen_offset)
    boxes = env.object_boxes("right")
    env.reset(seed=5, options={"task": "microwave"})
    env.restore(state)
    assert env.task == "hinge_cabinet"
    for name, box in env.object_boxes("right").items():
        np.testing.assert_allclose(box, boxes[name], atol=1e-9)


@pytest.mark.parametrize("vector", [np.zeros(ENV_STATE_DIM - 1), np.r_[np.zeros(ENV_STATE_DIM - 1), 7.0]])
def test_a_foreign_environment_state_is_refused(vector):
    with pytest.raises(ValueError, match="environment_state"):
        KitchenSceneState.from_vector(vector)


@pytest.mark.parametrize("task", sorted(TASKS))
@pytest.mark.parametrize("camera", ["left", "right"])
def test_sim_boxes_match_the_env_for_every_task_and_view(env, task, camera):
    backend = make_backend(MLLMConfig(backend="sim", camera=camera))
    obs, _ = env.reset(seed=2, options={"task": task})
    truth = env.object_boxes(camera)
    answer = backend.augment(obs["pixels"], env.task_description, obs["environment_state"])
    backend.offload()
    name = TASKS[task].object_name
    assert [o.name for o in answer.objects] == [name], "only the task's object is boxed, no distractor"
    np.testing.assert_allclose(answer.objects[0].box, truth[name], atol=1e-9)
    np.testing.assert_allclose(answer.robot_box, truth[ROBOT_NAME], atol=1e-9)
    assert answer.objects[0].direction == relative_direction(answer.objects[0].box, answer.robot_box)
    assert answer.instruction == env.task_description and answer.embedding is None
    parsed = AugmentedInstruction.from_text(answer.to_text())
    assert parsed.instruction == env.task_description, "the user's words are kept"
    assert [(o.name, o.direction) for o in parsed.objects] == [(name, answer.objects[0].direction)]
    np.testing.assert_allclose(parsed.objects[0].box, answer.objects[0].box, atol=5e-4)


def test_sim_without_scene_state_or_with_an_unknown_camera_is_a_clear_error(env):
    obs, _ = env.reset(seed=0, options={"task": "microwave"})
    backend = make_backend(MLLMConfig(backend="sim"))
    with pytest.raises(ValueError, match="environment_state"):
        backend.augment(obs["pixels"], env.task_description, None)
    with pytest.raises(ValueError, match=r"mllm\.camera"):
        make_backend(MLLMConfig(backend="sim", camera="wrist")).augment(
            obs["pixels"], env.task_description, obs["environment_state"]
        )
