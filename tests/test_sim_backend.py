"""The `sim` backend: the Kitchen's scene state in `environment_state`, restored in another copy of the model,
gives the same boxes the env projects, in the paper's augmented form."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv
from lerobot_oci.envs.kitchen.state import (
    ENV_STATE_DIM,
    FIRST_ENVIRONMENT_STATES_FILE,
    KITCHEN_QPOS_DIM,
    TASK_NUMBERS,
    KitchenSceneState,
    read_first_environment_states,
    write_first_environment_states,
)
from lerobot_oci.envs.kitchen.tasks import TASKS
from lerobot_oci.instruction import ROBOT_NAME, AugmentedInstruction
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


# The numbers datasets recorded so far carry in their last entry; changing one would silently re-label them.
RECORDED_TASK_NUMBERS = {"slide_cabinet": 0, "hinge_cabinet": 1, "light_switch": 2, "bottom_burner": 3, "microwave": 4}


@pytest.mark.parametrize("task", sorted(RECORDED_TASK_NUMBERS))
def test_a_stored_state_names_its_task_by_a_fixed_number(task):
    vector = KitchenSceneState(np.zeros(KITCHEN_QPOS_DIM), np.zeros(3), task).to_vector()
    assert vector[-1] == RECORDED_TASK_NUMBERS[task]
    assert KitchenSceneState.from_vector(vector).task == task


def test_every_task_has_its_own_state_number():
    assert set(TASK_NUMBERS) == set(TASKS) and len(set(TASK_NUMBERS.values())) == len(TASKS)


def test_the_first_states_side_file_reads_its_layout_and_the_unversioned_one(tmp_path):
    (tmp_path / "meta").mkdir()
    states = {0: [0.5] * ENV_STATE_DIM, 3: [0.25] * ENV_STATE_DIM}
    write_first_environment_states(tmp_path, states)
    read = read_first_environment_states(tmp_path)
    assert sorted(read) == [0, 3] and read[3].tolist() == states[3]
    side_file = tmp_path / FIRST_ENVIRONMENT_STATES_FILE
    side_file.write_text(json.dumps({"0": states[0]}))  # as datasets recorded before the version was stored
    assert read_first_environment_states(tmp_path)[0].tolist() == states[0]
    side_file.write_text(json.dumps({"layout_version": 2, "states": {}}))
    with pytest.raises(ValueError, match=r"layout version 2.*record-kitchen"):
        read_first_environment_states(tmp_path)


# The direction of each task's object seen from the robot, worked out by hand from the paper's definition
# (image coordinates, y down; see `relative_direction`) for the seed-2 scene's boxes [xmin, ymin, xmax, ymax].
# Every object here overlaps the robot's (large) box on both axes, so its direction is the 45-degree sector of
# its centre seen from the robot's centre, angle = atan2(robot_cy - cy, cx - robot_cx):
EXPECTED_DIRECTION = {
    # knob [0.527, 0.380, 0.569, 0.434], arm [0.508, 0.422, 0.925, 0.763]: dx -0.17, dy +0.19, 132 deg
    ("bottom_burner", "left"): "upper-left",
    # knob [0.423, 0.445, 0.466, 0.494], arm [0.230, 0.470, 0.529, 0.897]: dx +0.07, dy +0.21, 73 deg
    ("bottom_burner", "right"): "top",
    # cabinet [0.095, 0.087, 0.570, 0.407], arm [0.436, 0.272, 0.925, 0.763]: dx -0.35, dy +0.27, 142 deg
    ("hinge_cabinet", "left"): "upper-left",
    # cabinet [0.131, 0.139, 0.535, 0.403], arm [0.190, 0.318, 0.529, 0.897]: dx -0.03, dy +0.34, 95 deg
    ("hinge_cabinet", "right"): "top",
    # switch [0.484, 0.384, 0.537, 0.421], arm [0.502, 0.401, 0.925, 0.763]: dx -0.20, dy +0.18, 139 deg
    ("light_switch", "left"): "upper-left",
    # switch [0.381, 0.430, 0.403, 0.468], arm [0.231, 0.451, 0.529, 0.897]: dx +0.01, dy +0.23, 87 deg
    ("light_switch", "right"): "top",
    # microwave [0.085, 0.463, 0.496, 0.820], arm [0.429, 0.501, 0.925, 0.763]: dx -0.39, dy -0.01, 181 deg
    ("microwave", "left"): "left",
    # microwave [0.069, 0.458, 0.400, 0.685], arm [0.208, 0.612, 0.529, 0.897]: dx -0.13, dy +0.18, 126 deg
    ("microwave", "right"): "upper-left",
    # cabinet [0.443, 0.051, 0.886, 0.321], arm [0.615, 0.234, 0.958, 0.763]: dx -0.12, dy +0.31, 111 deg
    ("slide_cabinet", "left"): "top",
    # cabinet [0.485, 0.158, 0.927, 0.436], arm [0.316, 0.333, 0.550, 0.897]: dx +0.27, dy +0.32, 49 deg
    ("slide_cabinet", "right"): "upper-right",
}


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
    assert answer.objects[0].direction == EXPECTED_DIRECTION[task, camera]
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
