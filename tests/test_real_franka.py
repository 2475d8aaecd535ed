"""The real-Franka converter: raw layout in, a LeRobot v3 dataset that reloads with the recorded numbers out."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets import LeRobotDataset
from PIL import Image

from lerobot_oci.cli import main as cli_main
from lerobot_oci.data.real_franka import (
    ACTION_NAMES,
    STATE_NAMES,
    NoEpisodeConvertedError,
    RawEpisodeError,
    convert_real_franka,
    load_raw_episode,
    load_real_franka_tasks,
    write_raw_episode,
)

H, W = 32, 40
REPO_ID = "local/real_franka_test"


def _frames(n: int, colour: tuple[int, int, int], seed: int) -> list[np.ndarray]:
    """A coloured square moving over a shaded table whose tint depends on the seed, so episodes differ."""
    tint = np.random.default_rng(seed).integers(80, 140, size=3)
    shade = np.linspace(-30, 30, W)[None, :, None] + np.linspace(-15, 15, H)[:, None, None]
    table = (tint + shade).clip(0, 255).astype(np.uint8)
    frames = []
    for t in range(n):
        frame = table.copy()
        y, x = 4 + t, 3 + 3 * t
        frame[y : y + 10, x : x + 10] = colour
        frames.append(frame)
    return frames


def _streams(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "joint_positions": rng.uniform(-2.8, 2.8, size=(n, 7)),
        "gripper_width": rng.uniform(0.0, 0.08, size=n),
        "actions": rng.uniform(-2.8, 2.8, size=(n, 8)),
    }


def _record(folder: Path, n: int = 6, seed: int = 0, instruction: str = "Put the cube into the left box.", **kw):
    """Write one episode; keyword arguments replace any stream, frames or metadata."""
    args = {
        "front_frames": _frames(n, (220, 40, 40), seed),
        "wrist_frames": _frames(n, (40, 70, 220), seed + 100),
        **_streams(n, seed),
        "instruction": instruction,
        "fps": 10,
        **kw,
    }
    return write_raw_episode(folder, **args)


def _rgb(value) -> np.ndarray:
    """A loaded camera frame (float CHW in [0, 1]) back as HWC uint8."""
    return (value.numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8)


INSTRUCTIONS = [
    "Put the cube into the left box.",
    "Put the red cube into the box of the same colour.",
    "Open the top cover of the box.",
]


@pytest.fixture
def raw_root(tmp_path: Path) -> Path:
    root = tmp_path / "raw"
    for index, (n, instruction) in enumerate(zip((5, 6, 7), INSTRUCTIONS, strict=True)):
        _record(root / f"episode_{index:03d}", n=n, seed=index, instruction=instruction, task_id=index + 1)
    return root


def test_converted_dataset_reloads_with_the_raw_numbers_and_frames(raw_root, tmp_path):
    out = tmp_path / "lerobot"
    report = convert_real_franka(raw_root, out, repo_id=REPO_ID, use_videos=False)
    assert [e.folder for e in report.converted] == ["episode_000", "episode_001", "episode_002"]
    assert [e.task_id for e in report.converted] == [1, 2, 3]
    assert report.skipped == [] and report.total_frames == 18 and report.fps == 10

    dataset = LeRobotDataset(REPO_ID, root=out)
    assert dataset.num_episodes == 3 and dataset.num_frames == 18 and dataset.fps == 10
    assert dataset.meta.robot_type == "franka"
    features = dataset.meta.features
    for camera in ("front", "wrist"):
        assert features[f"observation.images.{camera}"]["dtype"] == "image"
        assert tuple(features[f"observation.images.{camera}"]["shape"]) == (H, W, 3)
    assert features["observation.state"]["dtype"] == "float32"
    assert tuple(features["observation.state"]["shape"]) == (8,)
    assert features["observation.state"]["names"] == STATE_NAMES
    assert features["action"]["dtype"] == "float32" and tuple(features["action"]["shape"]) == (8,)
    assert features["action"]["names"] == ACTION_NAMES
    assert list(dataset.meta.episodes["tasks"]) == [[instruction] for instruction in INSTRUCTIONS]

    start = 0
    for index, n in enumerate((5, 6, 7)):
        raw = load_raw_episode(raw_root / f"episode_{index:03d}")
        streams = _streams(n, index)
        expected_state = np.concatenate([streams["joint_positions"], streams["gripper_width"][:, None]], axis=1)
        fronts, wrists = _frames(n, (220, 40, 40), index), _frames(n, (40, 70, 220), index + 100)
        for t in range(n):
            item = dataset[start + t]
            assert item["episode_index"].item() == index and item["frame_index"].item() == t
            assert item["task"] == INSTRUCTIONS[index] == raw.instruction
            np.testing.assert_array_equal(item["observation.state"].numpy(), expected_state[t].astype(np.float32))
            np.testing.assert_array_equal(item["action"].numpy(), streams["actions"][t].astype(np.float32))
            np.testing.assert_array_equal(_rgb(item["observation.images.front"]), fronts[t])
            np.testing.assert_array_equal(_rgb(item["observation.images.wrist"]), wrists[t])
        start += n


def test_video_dataset_keeps_the_frames_close(raw_root, tmp_path):
    out = tmp_path / "lerobot"
    convert_real_franka(raw_root, out, repo_id=REPO_ID, use_videos=True)
    dataset = LeRobotDataset(REPO_ID, root=out)
    assert dataset.meta.video_keys == ["observation.images.front", "observation.images.wrist"]
    assert dataset.num_frames == 18
    fronts = _frames(7, (220, 40, 40), 2)
    errors = [
        np.abs(_rgb(dataset[11 + t]["observation.images.front"]).astype(float) - fronts[t]).mean() for t in range(7)
    ]
    assert max(errors) < 8, errors
    # The moving square is where the raw frame has it: the video is of this episode, in order.
    last = _rgb(dataset[17]["observation.images.front"]).astype(int)
    assert last[10:20, 21:31, 0].mean() > 180 and last[10:20, 21:31, 2].mean() < 90


def test_mismatched_stream_lengths_name_the_streams(tmp_path):
    folder = _record(tmp_path / "ep", n=6, gripper_width=np.zeros(5), actions=np.zeros((7, 8)))
    with pytest.raises(RawEpisodeError, match="stream lengths differ") as info:
        load_raw_episode(folder)
    message = str(info.value)
    assert "gripper_width: 5" in message and "actions: 7" in message and "front: 6" in message


def _break(folder: Path, how: str) -> None:
    meta_path = folder / "meta.json"
    meta = json.loads(meta_path.read_text())
    if how == "missing joint_positions":
        (folder / "joint_positions.npy").unlink()
    elif how == "missing camera":
        for path in (folder / "wrist").iterdir():
            path.unlink()
        (folder / "wrist").rmdir()
    elif how == "wrong joint count":
        np.save(folder / "joint_positions.npy", np.zeros((6, 6)))
    elif how == "2-d gripper":
        np.save(folder / "gripper_width.npy", np.zeros((6, 1)))
    elif how == "non-finite":
        actions = np.load(folder / "actions.npy")
        actions[3, 2] = np.nan
        np.save(folder / "actions.npy", actions)
    elif how == "float32 overflow":
        np.save(folder / "gripper_width.npy", np.full(6, 1e300))
    elif how == "empty instruction":
        meta_path.write_text(json.dumps({**meta, "instruction": "  "}))
    elif how == "bad fps":
        meta_path.write_text(json.dumps({**meta, "fps": 0}))
    elif how == "unknown task":
        meta_path.write_text(json.dumps({**meta, "task_id": 9}))
    elif how == "bad json":
        meta_path.write_text("{instruction:")
    elif how == "unreadable image":
        (folder / "front" / "000002.png").write_bytes(b"not a png")
    elif how == "truncated image":
        path = folder / "front" / "000002.png"
        path.write_bytes(path.read_bytes()[:60])
    elif how == "image size":
        Image.fromarray(np.zeros((H, W + 2, 3), np.uint8)).save(folder / "wrist" / "000004.png")
    elif how == "gap in frames":
        (folder / "front" / "000003.png").rename(folder / "front" / "000009.png")


@pytest.mark.parametrize(
    ("how", "fragment"),
    [
        ("missing joint_positions", "missing joint_positions.npy"),
        ("missing camera", "missing the wrist/ frame folder"),
        ("wrong joint count", "joint_positions.npy has shape (6, 6), expected (T, 7)"),
        ("2-d gripper", "gripper_width.npy has shape (6, 1), expected (T,)"),
        ("non-finite", "actions.npy has non-finite values at rows [3]"),
        ("float32 overflow", "gripper_width.npy has non-finite values"),
        ("empty instruction", "non-empty 'instruction'"),
        ("bad fps", "positive integer 'fps', got 0"),
        ("unknown task", "'task_id' 9 is not one of the real-Franka tasks [1, 2, 3, 4, 5]"),
        ("bad json", "meta.json is not valid JSON"),
        ("unreadable image", "cannot read front/000002.png"),
        ("truncated image", "cannot read front/000002.png"),
        ("image size", "wrist/000004.png is 42x32 (WxH) but wrist/000000.png is 40x32"),
        ("gap in frames", "missing frame [3]"),
    ],
)
def test_broken_episodes_say_what_is_wrong(tmp_path, how, fragment):
    folder = _record(tmp_path / "ep", n=6)
    load_raw_episode(folder)
    _break(folder, how)
    with pytest.raises(RawEpisodeError) as info:
        load_raw_episode(folder)
    assert fragment in str(info.value)
    assert str(info.value).startswith("ep: ")


def test_partly_broken_recording_converts_the_good_episode_and_lists_the_rest(tmp_path):
    raw = tmp_path / "raw"
    _record(raw / "a_good", n=5)
    _record(raw / "b_lengths", n=5, actions=np.zeros((4, 8)))
    _break(_record(raw / "c_missing", n=6), "missing joint_positions")
    _record(raw / "d_no_instruction", n=5, instruction="")
    (raw / "notes.txt").write_text("ignored: not an episode folder")
    (raw / ".cache").mkdir()

    out = tmp_path / "lerobot"
    report = convert_real_franka(raw, out, repo_id=REPO_ID, use_videos=False)
    assert [e.folder for e in report.converted] == ["a_good"]
    reasons = {e.folder: e.reason for e in report.skipped}
    assert list(reasons) == ["b_lengths", "c_missing", "d_no_instruction"]
    assert "stream lengths differ" in reasons["b_lengths"] and "actions: 4" in reasons["b_lengths"]
    assert reasons["c_missing"] == "missing joint_positions.npy"
    assert "non-empty 'instruction'" in reasons["d_no_instruction"]
    summary = report.summary()
    assert summary.startswith("converted 1 of 4 episodes") and "5 frames at 10 fps" in summary
    assert "  b_lengths: stream lengths differ" in summary
    dataset = LeRobotDataset(REPO_ID, root=out)
    assert dataset.num_episodes == 1 and dataset.num_frames == 5


def test_episodes_that_do_not_fit_the_first_one_are_skipped(tmp_path):
    raw = tmp_path / "raw"
    _record(raw / "a", n=5)
    _record(raw / "b_fps", n=5, fps=30)
    big = [np.zeros((H * 2, W * 2, 3), np.uint8)] * 5
    _record(raw / "c_size", n=5, wrist_frames=big)
    report = convert_real_franka(raw, tmp_path / "out", repo_id=REPO_ID, use_videos=False)
    assert [e.folder for e in report.converted] == ["a"]
    assert {e.folder: e.reason for e in report.skipped} == {
        "b_fps": "fps 30 differs from the dataset's 10",
        "c_size": "wrist frames are 80x64 (WxH), the dataset's are 40x32",
    }


def test_nothing_to_convert_raises_and_writes_nothing(tmp_path):
    raw = tmp_path / "raw"
    _record(raw / "only", n=5, instruction="")
    out = tmp_path / "lerobot"
    with pytest.raises(NoEpisodeConvertedError, match="no episode of") as info:
        convert_real_franka(raw, out)
    assert [e.folder for e in info.value.report.skipped] == ["only"]
    assert not out.exists()
    with pytest.raises(FileNotFoundError, match="does not exist"):
        convert_real_franka(tmp_path / "nowhere", out)
    out.mkdir()
    with pytest.raises(FileExistsError, match="already exists"):
        convert_real_franka(raw, out)


def test_cli_exit_codes(tmp_path, capsys):
    raw = tmp_path / "raw"
    _record(raw / "good", n=5)
    _record(raw / "bad", n=5, gripper_width=np.zeros(3))
    out = tmp_path / "lerobot"
    assert (
        cli_main(["convert-real-franka", "--raw", str(raw), "--root", str(out), "--repo-id", REPO_ID, "--no-videos"])
        == 0
    )
    printed = capsys.readouterr().out
    assert "converted 1 of 2 episodes" in printed and "bad: stream lengths differ" in printed
    assert LeRobotDataset(REPO_ID, root=out).meta.image_keys == ["observation.images.front", "observation.images.wrist"]

    assert cli_main(["convert-real-franka", "--raw", str(raw / "bad"), "--root", str(tmp_path / "other")]) == 1
    assert "no episode of" in capsys.readouterr().err
    assert cli_main(["convert-real-franka", "--raw", str(tmp_path / "nowhere"), "--root", str(tmp_path / "other")]) == 1


def test_write_raw_episode_refuses_bad_frames_and_overwrites(tmp_path):
    with pytest.raises(ValueError, match=r"front frame 0 must be HxWx3 uint8, got float64 \(32, 40, 3\)"):
        _record(tmp_path / "floats", front_frames=[np.zeros((H, W, 3))] * 6)
    folder = _record(tmp_path / "ep", task_id=4)
    assert json.loads((folder / "meta.json").read_text()) == {
        "instruction": "Put the cube into the left box.",
        "fps": 10,
        "task_id": 4,
    }
    with pytest.raises(FileExistsError):
        _record(folder)


def test_the_five_tasks_ship_with_the_package():
    tasks = load_real_franka_tasks()
    assert sorted(tasks) == [1, 2, 3, 4, 5]
    assert len({task.name for task in tasks.values()}) == 5
    for task in tasks.values():
        assert task.description and len(task.instructions) >= 3
        assert all(instruction.strip() and instruction.endswith(".") for instruction in task.instructions)
    assert "Put the cube into the left box." in tasks[1].instructions
    assert "Put the cube in the box in front of the robot." in tasks[5].instructions
