"""Kitchen demonstrations in LeRobot's format, and LeRobot's own train and eval loops on the `kitchen` env."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import tiny_train_args
from lerobot.datasets import LeRobotDataset

from lerobot_oci.cli import main as cli_main
from lerobot_oci.data.record_kitchen import RECORDING_FILE, record_kitchen
from lerobot_oci.envs.kitchen.tasks import ROBOT_NAME, TASKS

BIN = Path(sys.executable).parent
TASK_NAMES = ["light_switch", "bottom_burner"]


@pytest.fixture(scope="module")
def kitchen_demos(tmp_path_factory) -> Path:
    """Two expert demonstrations of two tasks at 32 px, recorded by the CLI on both cores."""
    root = tmp_path_factory.mktemp("kitchen") / "demos"
    argv = ["record-kitchen", "--tasks", ",".join(TASK_NAMES), "--episodes-per-task", "2", "--root", str(root)]
    assert cli_main([*argv, "--image-size", "32", "--workers", "2"]) == 0
    return root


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
    episodes = recording["episodes"]
    assert [e["task"] for e in episodes] == TASK_NAMES * 2
    assert len({e["seed"] for e in episodes}) == 4
    for episode in episodes:
        assert len(episode["first_state"]) == 33
        for view in ("left", "right"):
            boxes = episode["first_boxes"][view]
            assert set(boxes) == {TASKS[episode["task"]].object_name, ROBOT_NAME}
            assert all(0 <= v <= 1 for box in boxes.values() for v in box)
    assert recording["kept"] == dict.fromkeys(TASK_NAMES, 2)


def test_recording_refuses_bad_input_before_writing(tmp_path):
    with pytest.raises(ValueError, match="unknown Kitchen task"):
        record_kitchen(tmp_path / "new", tasks="microwave,fridge", episodes_per_task=1)
    with pytest.raises(ValueError, match="unknown camera view"):
        record_kitchen(tmp_path / "new", camera_views="left,ceiling", episodes_per_task=1)
    assert not (tmp_path / "new").exists()
    (tmp_path / "taken").mkdir()
    with pytest.raises(FileExistsError):
        record_kitchen(tmp_path / "taken", episodes_per_task=1)


@pytest.mark.slow
def test_stock_lerobot_eval_runs_a_trained_oci_checkpoint_on_kitchen(kitchen_demos, tmp_path, tiny_bert):
    """Record → `lerobot-train --policy.type=oci` → `lerobot-eval --env.type=kitchen`, all LeRobot's own CLIs."""
    train = tmp_path / "train"
    args = tiny_train_args(kitchen_demos, tiny_bert, train, steps=2, batch_size=4, repo_id="local/kitchen")
    subprocess.run([str(BIN / "lerobot-train"), *args], check=True, capture_output=True, text=True)
    checkpoint = train / "checkpoints" / "last" / "pretrained_model"
    evaluation = tmp_path / "eval"
    command = [
        str(BIN / "lerobot-eval"),
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        "--env.type=kitchen",
        "--env.task=light_switch",
        "--env.image_size=32",
        "--env.episode_length=4",
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
        "--eval.use_async_envs=false",
        f"--output_dir={evaluation}",
    ]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]
    info = json.loads((evaluation / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2
    assert overall["pc_success"] == 0.0, "four steps cannot turn the light switch on"
