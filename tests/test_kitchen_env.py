"""The Kitchen env: gymnasium's checker, determinism, strict success by the expert, boxes against
segmentation, the moved layout, and clear errors for bad names."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from lerobot_oci.envs.kitchen.config import KitchenEnvConfig
from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv
from lerobot_oci.envs.kitchen.expert import SLIP_PUSH, SLIP_STEPS, ScriptedExpert, draw_slip, rollout
from lerobot_oci.envs.kitchen.scene import SceneCamera
from lerobot_oci.envs.kitchen.tasks import TASKS
from lerobot_oci.instruction import ROBOT_NAME, box_iou


@pytest.fixture(scope="module")
def env():
    env = FrankaKitchenEnv(task="all", image_size=96)
    yield env
    env.close()


@pytest.mark.parametrize("task", sorted(TASKS))
def test_passes_gymnasium_env_checker(task):
    env = FrankaKitchenEnv(task=task, image_size=32)
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()


def test_observation_is_lerobot_raw_form(env):
    obs, info = env.reset(seed=3, options={"task": "microwave"})
    assert set(obs["pixels"]) == {"left", "right"}
    assert obs["pixels"]["left"].shape == (96, 96, 3) and obs["pixels"]["left"].dtype == np.uint8
    np.testing.assert_allclose(obs["agent_pos"], env.data.qpos[:9], atol=0.05)
    assert env.task == "microwave" and env.task_description == TASKS["microwave"].instruction
    assert info["is_success"] is False
    assert not np.array_equal(obs["pixels"]["left"], obs["pixels"]["right"])


def test_render_reuses_the_observed_frame_until_the_scene_changes(env, monkeypatch):
    obs, _ = env.reset(seed=5, options={"task": "light_switch"})
    obs, *_ = env.step(env.action_space.sample() * 0.2)
    renders = []
    original = SceneCamera.render
    monkeypatch.setattr(SceneCamera, "render", lambda camera, data: renders.append(1) or original(camera, data))
    assert np.array_equal(env.render(), obs["pixels"]["left"]) and not renders, "the step's frame, not a new render"
    assert np.array_equal(env.render(), env.render_views()["left"]), "and it is the current scene"
    renders.clear()
    moved = env.scene_state()
    moved.qpos[0] += 0.3  # turn the arm's base: the picture changes
    env.restore(moved)
    assert not np.array_equal(env.render(), obs["pixels"]["left"]) and renders, "a restored scene is rendered anew"


def test_same_seed_same_first_observation_and_expert_episode(env):
    expert = ScriptedExpert(env)

    def episode(seed):
        actions = []
        first = env.reset(seed=seed, options={"task": "light_switch"})[0]
        success, _ = rollout(env, expert, seed, task="light_switch", on_step=lambda obs, a: actions.append(a))
        return first, np.stack(actions), success

    first_a, actions_a, success_a = episode(11)
    first_b, actions_b, success_b = episode(11)
    first_c, _, _ = episode(12)
    for view in first_a["pixels"]:
        np.testing.assert_array_equal(first_a["pixels"][view], first_b["pixels"][view])
    np.testing.assert_array_equal(first_a["agent_pos"], first_b["agent_pos"])
    np.testing.assert_array_equal(actions_a, actions_b)
    assert success_a and success_b
    assert not np.array_equal(first_a["agent_pos"], first_c["agent_pos"])


def _rollout_recording(env, monkeypatch, seed, task=None, regrasp=False, **perturbation):
    """The expert's labels, what the arm executed, the success and the expert's re-grasps of one rollout."""
    labels, executed = [], []
    step = env.step

    def record_step(action):
        executed.append(np.array(action))
        return step(action)

    monkeypatch.setattr(env, "step", record_step)
    expert = ScriptedExpert(env, regrasp=regrasp)
    success, _ = rollout(
        env, expert, seed, task=task, on_step=lambda _, action: labels.append(action.copy()), **perturbation
    )
    monkeypatch.setattr(env, "step", step)
    return np.stack(labels), np.stack(executed), success, expert.regrasps


def test_action_noise_perturbs_what_the_arm_executes_but_not_the_labels_or_the_fingers(env, monkeypatch):
    sigma = 0.1
    labels, executed, _, _ = _rollout_recording(env, monkeypatch, 7, task="light_switch", action_noise=sigma)
    inside = np.abs(executed[:, :7]) < 1.0  # entries the [-1, 1] clip left alone
    difference = (executed[:, :7] - labels[:, :7])[inside]
    assert abs(difference.std() - sigma) < 0.03 and abs(difference.mean()) < 0.03, "N(0, sigma) on the arm"
    np.testing.assert_array_equal(executed[:, 7:], labels[:, 7:])  # the fingers: exactly the expert's

    # And the labels are the expert's own actions on the states the noisy episode reached: replaying the
    # executed actions from the same reset makes the expert say the same thing at every step.
    expert = ScriptedExpert(env)
    env.reset(seed=7, options={"task": "light_switch"})
    for label, action in zip(labels, executed, strict=True):
        np.testing.assert_allclose(expert.act(), label, atol=1e-6)
        env.step(action)


@pytest.fixture(scope="module")
def slipping_env():
    """A hinged-cabinet env with room for a re-grasp (the recorder's 1.5 times the task's 80 steps)."""
    env = FrankaKitchenEnv(task="hinge_cabinet", camera_views="left", image_size=32, episode_length=120)
    yield env
    env.close()


# Seed 1 of the hinged cabinet: the push pulls the bar out of the fingers.
SLIPPING_SEED = 1


def test_a_slip_pushes_only_the_arm_once_for_its_steps(slipping_env, monkeypatch):
    _, push = draw_slip(SLIPPING_SEED, 1.0)
    assert np.linalg.norm(push) == pytest.approx(SLIP_PUSH)
    labels, executed, _, _ = _rollout_recording(
        slipping_env, monkeypatch, SLIPPING_SEED, regrasp=True, slip_rate=1.0, horizon=120
    )
    pushed = np.flatnonzero(np.abs(executed[:, :7] - labels[:, :7]).max(axis=1) > 1e-6)
    assert len(pushed) == SLIP_STEPS and np.all(np.diff(pushed) == 1), "one push, for SLIP_STEPS steps in a row"
    inside = np.abs(executed[pushed, :7]) < 1.0  # entries the [-1, 1] clip left alone
    assert inside.sum() >= SLIP_STEPS
    np.testing.assert_allclose(
        (executed[pushed, :7] - labels[pushed, :7])[inside], np.broadcast_to(push, inside.shape)[inside], atol=1e-6
    )
    np.testing.assert_array_equal(executed[:, 7:], labels[:, 7:])  # the fingers: exactly the expert's
    assert draw_slip(SLIPPING_SEED, 0.0)[0] is None
    clean_labels, clean_executed, _, _ = _rollout_recording(
        slipping_env, monkeypatch, SLIPPING_SEED, regrasp=True, slip_rate=0.0, horizon=120
    )
    np.testing.assert_array_equal(clean_executed, clean_labels)


def test_the_expert_grasps_again_a_handle_that_slipped_out_of_its_fingers(slipping_env, monkeypatch):
    labels, _, success, regrasps = _rollout_recording(
        slipping_env, monkeypatch, SLIPPING_SEED, regrasp=True, slip_rate=1.0, horizon=120
    )
    assert regrasps == 1 and success, "the push pulled the bar out; the expert took it again and opened the door"
    # After the slip the labels open the fingers again (a finger increment above 0.1; a held or still gripper's
    # jitters by 0.01), which only a re-grasp does: in a clean episode they close once and stay closed.
    assert np.any(labels[_first_close(labels) :, 7] > 0.1), "the fingers open again after the first close"
    clean_labels, _, clean_success, clean_regrasps = _rollout_recording(
        slipping_env, monkeypatch, SLIPPING_SEED, regrasp=True, horizon=120
    )
    assert clean_success and clean_regrasps == 0
    assert not np.any(clean_labels[_first_close(clean_labels) :, 7] > 0.1)
    # Without `regrasp` (clean and DART-style recordings) the slipped episode is lost, as it always was.
    _, _, kept_success, kept_regrasps = _rollout_recording(
        slipping_env, monkeypatch, SLIPPING_SEED, slip_rate=1.0, horizon=120
    )
    assert not kept_success and kept_regrasps == 0


def _first_close(labels: np.ndarray) -> int:
    return int(np.flatnonzero(labels[:, 7] < -0.1)[0])


@pytest.mark.parametrize("task", sorted(TASKS))
def test_expert_reaches_strict_success_within_the_horizon(env, task):
    success, steps = rollout(env, ScriptedExpert(env), seed=5, task=task)
    assert success, f"expert failed {task}"
    assert steps <= TASKS[task].max_episode_steps
    assert TASKS[task].is_success(env.joint_position())


def test_all_mode_draws_tasks_per_episode(env):
    drawn = set()
    for seed in range(12):
        env.reset(seed=seed)
        drawn.add(env.task)
        assert env.task_description == TASKS[env.task].instruction
    assert len(drawn) >= 4


@pytest.fixture(scope="module")
def env_224():
    """At the MLLM's input size, so the light switch (~3 % of the image wide) spans enough pixels."""
    env = FrankaKitchenEnv(task="all", image_size=224)
    yield env
    env.close()


@pytest.mark.parametrize("task", sorted(TASKS))
def test_projected_boxes_lie_in_the_image_and_match_segmentation(env_224, task):
    env = env_224
    env.reset(seed=0, options={"task": task})
    for view in env.view_names:
        boxes, masks = env.object_boxes(view), env.segmentation_boxes(view)
        assert set(boxes) == {TASKS[task].object_name, ROBOT_NAME}
        task_box = boxes[TASKS[task].object_name]
        assert 0.0 < task_box[0] < task_box[2] < 1.0 and 0.0 < task_box[1] < task_box[3] < 1.0, "object cut off"
        for name, box in boxes.items():
            assert 0.0 <= box[0] < box[2] <= 1.0 and 0.0 <= box[1] < box[3] <= 1.0, (view, name, box)
            assert masks[name] is not None, f"{name} not visible in {view}"
            assert box_iou(box, masks[name]) > 0.5, (view, name, box, masks[name])


def test_moving_the_kitchen_moves_the_objects_not_the_robot():
    env = FrankaKitchenEnv(task="microwave", image_size=64, layout_noise=0.05)
    scenes = []
    try:
        for seed in (1, 2):
            env.reset(seed=seed)
            scenes.append(
                (
                    env.kitchen_offset.copy(),
                    env.data.body("microwave").xpos.copy(),
                    env.data.body("panda0_link0").xpos.copy(),
                    env.object_boxes("left")["microwave"],
                )
            )
    finally:
        env.close()
    (offset_1, microwave_1, base_1, box_1), (offset_2, microwave_2, base_2, box_2) = scenes
    assert np.abs(offset_1).max() <= 0.05 and not np.allclose(offset_1, offset_2)
    np.testing.assert_allclose(microwave_2 - microwave_1, offset_2 - offset_1, atol=1e-9)
    np.testing.assert_array_equal(base_1, base_2)
    assert np.abs(box_1 - box_2).max() > 0.005


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"task": "open_fridge"}, "unknown Kitchen task"),
        ({"task": ""}, "no Kitchen task"),
        ({"camera_views": "left,top"}, "unknown camera view"),
        ({"layout_noise": -0.1}, "cannot be negative"),
    ],
)
def test_bad_names_get_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FrankaKitchenEnv(**kwargs)


def test_env_config_maps_features():
    config = KitchenEnvConfig(task="all", camera_views="right", image_size=64)
    assert config.features_map == {
        "action": "action",
        "agent_pos": "observation.state",
        "pixels/right": "observation.images.right",
    }
    assert config.features["pixels/right"].shape == (64, 64, 3)


def test_lerobot_eval_holds_only_the_running_task_s_simulators(monkeypatch):
    # lerobot-eval makes every task's vector env first, then runs and closes them one by one: each task's
    # sub-envs (a MuJoCo model and scenes each, ~150 MB at 128 px) must exist only while that task runs.
    live = []
    build, close = FrankaKitchenEnv.__init__, FrankaKitchenEnv.close

    def counted_build(self, *args, **kwargs):
        build(self, *args, **kwargs)
        live.append(self)

    def counted_close(self):
        close(self)
        live.remove(self)

    monkeypatch.setattr(FrankaKitchenEnv, "__init__", counted_build)
    monkeypatch.setattr(FrankaKitchenEnv, "close", counted_close)
    config = KitchenEnvConfig(task="slide_cabinet,microwave", split_tasks=True, camera_views="left", image_size=32)
    envs = config.create_envs(n_envs=2)
    slide, microwave = envs["slide_cabinet"][0], envs["microwave"][0]
    assert slide.num_envs == 2 and not live, "sizing the batches must build nothing"
    assert not hasattr(microwave, "_ensure") and not live, "lerobot-eval's prefetch probe must build nothing"
    slide.reset(seed=[0, 1])
    assert [env.task for env in live] == ["slide_cabinet"] * 2
    slide.close()
    assert not live
    microwave.reset(seed=[0, 1])
    assert [env.task for env in live] == ["microwave"] * 2
    assert slide.call("task") == ("slide_cabinet",) * 2, "a closed task is built again when used again"
    assert len(live) == 4
    for vector in (slide, microwave):
        vector.close()
    assert not live
