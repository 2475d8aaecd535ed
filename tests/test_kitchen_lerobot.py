"""Kitchen demonstrations in LeRobot's format, and LeRobot's own train and eval loops on the `kitchen` env."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import KITCHEN_DEMO_TASKS as TASK_NAMES
from conftest import tiny_train_args
from lerobot.datasets import LeRobotDataset

from lerobot_oci.annotations import ANNOTATIONS_DIR
from lerobot_oci.data.record_kitchen import RECORDING_FILE, record_kitchen, recorded_episodes
from lerobot_oci.envs.kitchen.state import KitchenSceneState, read_first_environment_states
from lerobot_oci.envs.kitchen.tasks import TASKS
from lerobot_oci.instruction import ROBOT_NAME, AugmentedInstruction

BIN = Path(sys.executable).parent


def test_recorded_dataset_reloads_offline_with_its_features(kitchen_demos):
    dataset = LeRobotDataset("local/kitchen", root=kitchen_demos)
    meta = dataset.meta
    assert meta.fps == 12 and meta.total_episodes == 4
    assert meta.camera_keys == ["observation.images.left", "observation.images.right"]
    assert meta.features["observation.state"]["shape"] == (9,) and meta.features["action"]["shape"] == (9,)
    tasks = [meta.episodes[i]["tasks"] for i in range(4)]
    expected = [TASKS[name].instruction for name in TASK_NAMES] * 2
    assert tasks == [[instruction] for instruction in expected], "one task per episode, round-robin over tasks"
    item = dataset[0]
    assert item["observation.images.left"].shape == (3, 32, 32)
    assert item["task"] == TASKS["light_switch"].instruction
    lengths = [meta.episodes[i]["length"] for i in range(4)]
    assert all(5 < n <= TASKS[name].max_episode_steps for n, name in zip(lengths, TASK_NAMES * 2, strict=True))
    actions = np.stack([dataset[i]["action"].numpy() for i in range(lengths[0])])
    assert np.abs(actions).max() <= 1.0 and np.abs(actions).max() > 0.1


def test_recording_keeps_seeds_and_first_frame_boxes(kitchen_demos):
    recording = json.loads((kitchen_demos / RECORDING_FILE).read_text())
    first_states = read_first_environment_states(kitchen_demos)
    episodes = recording["episodes"]
    assert [e["task"] for e in episodes] == TASK_NAMES * 2
    assert len({e["seed"] for e in episodes}) == 4
    for episode in episodes:
        assert KitchenSceneState.from_vector(first_states[episode["episode_index"]]).task == episode["task"]
        for view in ("left", "right"):
            boxes = episode["first_boxes"][view]
            assert set(boxes) == {TASKS[episode["task"]].object_name, ROBOT_NAME}
            assert all(0 <= v <= 1 for box in boxes.values() for v in box)
    assert recording["kept"] == dict.fromkeys(TASK_NAMES, 2)


def test_the_recorded_episodes_are_keyed_by_their_dataset_index_and_a_foreign_dataset_is_named(kitchen_demos, tmp_path):
    episodes = recorded_episodes(kitchen_demos)
    dataset = LeRobotDataset("local/kitchen", root=kitchen_demos)
    # Episode e of the report is episode e of the dataset: the same task as LeRobot's own episode metadata says.
    assert sorted(episodes) == list(range(dataset.meta.total_episodes))
    for index, record in episodes.items():
        assert dataset.meta.episodes[index]["tasks"] == [record["instruction"]]
    with pytest.raises(FileNotFoundError, match=r"kitchen_recording.json: missing; only datasets made by lerobot-oci"):
        recorded_episodes(tmp_path)


def test_recording_refuses_bad_input_before_writing(tmp_path):
    with pytest.raises(ValueError, match="unknown Kitchen task"):
        record_kitchen(tmp_path / "new", tasks="microwave,fridge", episodes_per_task=1)
    with pytest.raises(ValueError, match="unknown camera view"):
        record_kitchen(tmp_path / "new", camera_views="left,ceiling", episodes_per_task=1)
    assert not (tmp_path / "new").exists()
    (tmp_path / "taken").mkdir()
    with pytest.raises(FileExistsError):
        record_kitchen(tmp_path / "taken", episodes_per_task=1)


def test_a_recording_with_slips_keeps_the_re_grasp_past_the_tasks_horizon():
    """A worker recording with slips re-grasps (the slipped hinged-cabinet seed of test_kitchen_env) and keeps
    the episode though it runs past the task's 80 steps: it may take RECOVERY_HORIZON times as long."""
    from lerobot_oci.data import record_kitchen as recorder

    tasks = ["hinge_cabinet"]
    env_kwargs = {"task": "all", "camera_views": ["left"], "image_size": 32, "layout_noise": 0.0}
    recorder._init_worker(
        {**env_kwargs, "episode_length": recorder._recording_horizon(tasks, 1.0)},
        {"action_noise": 0.0, "slip_rate": 1.0},
    )
    try:
        episode = recorder._record_one(("hinge_cabinet", 1))
    finally:
        recorder._worker_env.close()
    assert episode is not None and episode.regrasps == 1
    assert (
        TASKS["hinge_cabinet"].max_episode_steps
        < len(episode.actions)
        <= 1.5 * TASKS["hinge_cabinet"].max_episode_steps
    )
    assert recorder._recording_horizon(tasks, 0.0) is None, "without slips, the task's own horizon"


def test_a_terminated_recording_takes_its_workers_with_it(tmp_path):
    """`kill` (SIGTERM) on a recording must not leave its two simulator workers running."""
    command = [str(BIN / "lerobot-oci"), "record-kitchen", "--root", str(tmp_path / "demos"), "--tasks", "light_switch"]
    command += ["--episodes-per-task", "50", "--camera-views", "left", "--image-size", "32", "--workers", "2"]
    recording = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def children() -> list[int]:
        found = subprocess.run(["pgrep", "-P", str(recording.pid)], capture_output=True, text=True).stdout
        return [int(pid) for pid in found.split()]

    deadline = time.monotonic() + 180
    while not (tmp_path / "demos" / "meta").exists() or len(children()) < 3:  # 2 workers + resource tracker
        assert recording.poll() is None and time.monotonic() < deadline, "the recording never started its pool"
        time.sleep(0.5)
    started = children()
    recording.send_signal(signal.SIGTERM)
    assert recording.wait(timeout=60) != 0

    def alive(pid: int) -> bool:
        try:
            return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
        except FileNotFoundError:
            return False

    deadline = time.monotonic() + 20
    while any(alive(pid) for pid in started) and time.monotonic() < deadline:
        time.sleep(0.5)
    survivors = [pid for pid in started if alive(pid)]
    for pid in survivors:  # not left to load the machine after a failure
        os.kill(pid, signal.SIGKILL)
    assert not survivors, "workers outlived the recording"


def _lerobot_eval(checkpoint: Path, output: Path, task: str, episode_length: int, episodes: int):
    """Stock `lerobot-eval` on the Kitchen at 32 px, batches of 2, in this process's CPU."""
    command = [
        str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", "--policy.device=cpu", "--env.type=kitchen",
        f"--env.task={task}", "--env.image_size=32", f"--env.episode_length={episode_length}",
        f"--eval.n_episodes={episodes}", "--eval.batch_size=2", "--eval.use_async_envs=false", f"--output_dir={output}",
    ]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]
    return result


@pytest.mark.slow
def test_stock_lerobot_eval_runs_a_trained_oci_checkpoint_on_kitchen(kitchen_demos, tmp_path, tiny_bert):
    """Record → `lerobot-train --policy.type=oci` → `lerobot-eval --env.type=kitchen`, all LeRobot's own CLIs."""
    train = tmp_path / "train"
    args = tiny_train_args(kitchen_demos, tiny_bert, train, steps=2, batch_size=4, repo_id="local/kitchen")
    subprocess.run([str(BIN / "lerobot-train"), *args], check=True, capture_output=True, text=True)
    checkpoint = train / "checkpoints" / "last" / "pretrained_model"
    evaluation = tmp_path / "eval"
    _lerobot_eval(checkpoint, evaluation, task="light_switch", episode_length=4, episodes=2)
    info = json.loads((evaluation / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2
    # One task group (the env type, no split_tasks) with one boolean success per episode, and the overall rate
    # is their mean in percent.
    assert [entry["task_group"] for entry in info["per_task"]] == ["kitchen"]
    successes = info["per_task"][0]["metrics"]["successes"]
    assert len(successes) == 2 and all(isinstance(s, bool) for s in successes), successes
    assert overall["pc_success"] == pytest.approx(100.0 * sum(successes) / 2)


@pytest.mark.slow
def test_sim_augmented_policy_asks_the_mllm_once_per_episode_in_stock_lerobot_eval(kitchen_demos, tmp_path, tiny_bert):
    """`lerobot-train` annotates the dataset first (no MLLM call per batch); `lerobot-eval` over 4 episodes in
    batches of 2 asks the backend exactly 4 times, each logged as one `OCI augment:` line."""
    demos = tmp_path / "demos"
    shutil.copytree(kitchen_demos, demos)
    train = tmp_path / "train"
    args = tiny_train_args(
        demos, tiny_bert, train, steps=2, batch_size=4, repo_id="local/kitchen", method=("--policy.mllm.backend=sim",)
    )
    trained = subprocess.run([str(BIN / "lerobot-train"), *args], capture_output=True, text=True)
    assert trained.returncode == 0, trained.stderr[-3000:]
    assert (demos / ANNOTATIONS_DIR / "sim" / "info.json").exists()
    assert "OCI augment:" not in trained.stdout + trained.stderr, "training reads annotations, never the MLLM"
    checkpoint = train / "checkpoints" / "last" / "pretrained_model"
    result = _lerobot_eval(checkpoint, tmp_path / "eval", task="all", episode_length=3, episodes=4)
    calls = [line for line in (result.stdout + result.stderr).splitlines() if "OCI augment:" in line]
    assert len(calls) == 4, calls
    parsed = [AugmentedInstruction.from_text(line.split("): ", 1)[1]) for line in calls]
    assert all(p.instruction in {t.instruction for t in TASKS.values()} and p.objects for p in parsed), calls
