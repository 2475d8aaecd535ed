"""Real-Franka recordings -> a LeRobot v3 dataset in the same schema OCI trains on in simulation.

The paper's real setup is a Franka arm with two RealSense RGB cameras, one on the hand (`wrist`) and one
in front of the table (`front`), and five tasks (`real_franka_tasks.json`, read by
`load_real_franka_tasks`). Robot drivers differ, so the converter reads one small, driver-neutral raw
layout that any capture script can write (`write_raw_episode` writes it):

    RAW_ROOT/
      <episode>/                  one folder per episode, any name; converted in sorted name order
        meta.json                 {"instruction": str, "fps": int, "task_id": int (optional, 1-5)}
        front/000000.png ...      T RGB frames of the front camera, numbered 0..T-1 (.png, .jpg or .jpeg)
        wrist/000000.png ...      T RGB frames of the hand camera, same numbering
        joint_positions.npy       (T, 7) measured arm joint positions q1..q7, rad
        gripper_width.npy         (T,)   measured finger opening, m (0 = closed, about 0.08 = open)
        actions.npy               (T, 8) commanded joint targets q1..q7 (rad) and gripper width target (m)

Row t of every stream belongs to the same instant. Other keys in `meta.json` (operator, date, ...) are
ignored; hidden folders and plain files in RAW_ROOT are ignored. Frames of one camera must all have one
size; non-RGB images (grey, RGBA) are converted to RGB. To use a camera's mp4 instead of frames, split it
first: `ffmpeg -i front.mp4 -start_number 0 front/%06d.png`.

The LeRobot dataset has `observation.images.front` and `observation.images.wrist` (video, or PNG images
with `use_videos=False`), `observation.state` = float32 `[q1..q7, gripper_width]` (8-d), `action` =
float32 `[q1..q7 targets, gripper width target]` (8-d), the instruction as every frame's task, and the
recording's fps. An episode that breaks the layout is skipped with its reason in the `ConversionReport`,
so one bad take does not cost a whole session's conversion.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
from lerobot.datasets import LeRobotDataset
from PIL import Image, UnidentifiedImageError
from tqdm import tqdm

from lerobot_oci.data.features import add_episode, camera_feature, vector_feature

CAMERAS = ("front", "wrist")
N_JOINTS = 7
STATE_NAMES = [*(f"joint_{i}" for i in range(1, N_JOINTS + 1)), "gripper_width"]
ACTION_NAMES = [*(f"joint_{i}_target" for i in range(1, N_JOINTS + 1)), "gripper_width_target"]
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
DEFAULT_REPO_ID = "local/real_franka"
ROBOT_TYPE = "franka"
TASKS_FILE = "real_franka_tasks.json"


class RawEpisodeError(ValueError):
    """A raw episode folder does not follow the documented layout."""


class NoEpisodeConvertedError(RuntimeError):
    """Not one episode of a raw recording could be converted; `report` says why for each."""

    def __init__(self, report: ConversionReport):
        super().__init__(f"no episode of {report.raw_root} could be converted\n{report.summary()}")
        self.report = report


@dataclass(frozen=True)
class RealFrankaTask:
    id: int
    name: str
    description: str
    instructions: tuple[str, ...]


def load_real_franka_tasks() -> dict[int, RealFrankaTask]:
    """The paper's five real tasks by id, from the JSON shipped in this package."""
    raw = json.loads(resources.files("lerobot_oci.data").joinpath(TASKS_FILE).read_text(encoding="utf-8"))
    tasks = {}
    for entry in raw["tasks"]:
        task = RealFrankaTask(entry["id"], entry["name"], entry["description"], tuple(entry["instructions"]))
        if task.id in tasks:
            raise ValueError(f"{TASKS_FILE} lists task id {task.id} twice")
        tasks[task.id] = task
    return tasks


@dataclass(frozen=True)
class RawEpisode:
    """One validated raw episode: metadata and arrays in memory, frames as paths (decoded when written)."""

    folder: Path
    instruction: str
    fps: int
    task_id: int | None
    frames: dict[str, list[Path]]
    joint_positions: np.ndarray
    gripper_width: np.ndarray
    actions: np.ndarray
    image_shapes: dict[str, tuple[int, int, int]]

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def state(self) -> np.ndarray:
        return np.concatenate([self.joint_positions, self.gripper_width[:, None]], axis=1)


def _read_meta(folder: Path) -> tuple[str, int, int | None]:
    path = folder / "meta.json"
    if not path.is_file():
        raise RawEpisodeError(f"{folder.name}: missing meta.json")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise RawEpisodeError(f"{folder.name}: meta.json is not valid JSON ({error})") from error
    if not isinstance(meta, dict):
        raise RawEpisodeError(f"{folder.name}: meta.json must hold an object, got {type(meta).__name__}")
    instruction = meta.get("instruction")
    if not isinstance(instruction, str) or not instruction.strip():
        raise RawEpisodeError(f"{folder.name}: meta.json needs a non-empty 'instruction' string, got {instruction!r}")
    fps = meta.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, int) or fps <= 0:
        raise RawEpisodeError(f"{folder.name}: meta.json needs a positive integer 'fps', got {fps!r}")
    task_id = meta.get("task_id")
    if task_id is not None:
        tasks = load_real_franka_tasks()
        if not isinstance(task_id, int) or isinstance(task_id, bool) or task_id not in tasks:
            raise RawEpisodeError(
                f"{folder.name}: meta.json 'task_id' {task_id!r} is not one of the real-Franka tasks {sorted(tasks)}"
            )
    return instruction.strip(), fps, task_id


def _read_array(folder: Path, name: str, width: int | None) -> np.ndarray:
    """A float32 (T,) or (T, width) stream; checked finite after the cast, where float64 could overflow."""
    path = folder / f"{name}.npy"
    if not path.is_file():
        raise RawEpisodeError(f"{folder.name}: missing {path.name}")
    try:
        array = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as error:
        raise RawEpisodeError(f"{folder.name}: cannot read {path.name} ({error})") from error
    expected = "(T,)" if width is None else f"(T, {width})"
    if array.ndim != (1 if width is None else 2) or (width is not None and array.shape[1] != width):
        raise RawEpisodeError(f"{folder.name}: {path.name} has shape {array.shape}, expected {expected}")
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise RawEpisodeError(f"{folder.name}: {path.name} has dtype {array.dtype}, expected a real number type")
    with np.errstate(over="ignore"):
        array = array.astype(np.float32)
    if not np.isfinite(array).all():
        rows = np.unique(np.nonzero(~np.isfinite(array))[0])
        raise RawEpisodeError(f"{folder.name}: {path.name} has non-finite values at rows {rows[:10].tolist()}")
    return array


def _list_frames(folder: Path, camera: str) -> list[Path]:
    directory = folder / camera
    if not directory.is_dir():
        raise RawEpisodeError(f"{folder.name}: missing the {camera}/ frame folder")
    files = [path for path in directory.iterdir() if path.suffix.lower() in IMAGE_SUFFIXES]
    if not files:
        raise RawEpisodeError(f"{folder.name}: {camera}/ holds no .png/.jpg frames")
    misnamed = [path.name for path in files if not path.stem.isdigit()]
    if misnamed:
        raise RawEpisodeError(f"{folder.name}: {camera}/ frames must be named by number, not {misnamed[:3]}")
    by_index = {int(path.stem): path for path in files}
    if len(by_index) != len(files):
        raise RawEpisodeError(f"{folder.name}: {camera}/ has several files with the same frame number")
    missing = sorted(set(range(len(files))) - set(by_index))
    if missing:
        raise RawEpisodeError(
            f"{folder.name}: {camera}/ frames must be numbered 0..{len(files) - 1}; missing frame {missing[:5]}"
        )
    return [by_index[index] for index in range(len(files))]


def _check_frames(folder: Path, camera: str, frames: list[Path]) -> tuple[int, int, int]:
    """Decode every frame once, so a truncated file is found before the dataset is touched."""
    shape = None
    for path in frames:
        try:
            with Image.open(path) as image:
                image.load()
                size = image.size
        except (UnidentifiedImageError, OSError, SyntaxError) as error:
            raise RawEpisodeError(f"{folder.name}: cannot read {camera}/{path.name} ({error})") from error
        frame_shape = (size[1], size[0], 3)
        if shape is None:
            shape = frame_shape
        elif frame_shape != shape:
            raise RawEpisodeError(
                f"{folder.name}: {camera}/{path.name} is {size[0]}x{size[1]} (WxH) but "
                f"{camera}/{frames[0].name} is {shape[1]}x{shape[0]}"
            )
    return shape


def load_raw_episode(folder: str | Path) -> RawEpisode:
    """Read and validate one episode folder of the raw layout; raise `RawEpisodeError` naming what is wrong."""
    folder = Path(folder)
    if not folder.is_dir():
        raise RawEpisodeError(f"{folder}: not a folder")
    instruction, fps, task_id = _read_meta(folder)
    frames = {camera: _list_frames(folder, camera) for camera in CAMERAS}
    joint_positions = _read_array(folder, "joint_positions", N_JOINTS)
    gripper_width = _read_array(folder, "gripper_width", None)
    actions = _read_array(folder, "actions", len(ACTION_NAMES))
    lengths = {
        **{camera: len(paths) for camera, paths in frames.items()},
        "joint_positions": len(joint_positions),
        "gripper_width": len(gripper_width),
        "actions": len(actions),
    }
    if len(set(lengths.values())) > 1:
        listed = ", ".join(f"{name}: {length}" for name, length in lengths.items())
        raise RawEpisodeError(f"{folder.name}: stream lengths differ ({listed})")
    image_shapes = {camera: _check_frames(folder, camera, paths) for camera, paths in frames.items()}
    return RawEpisode(folder, instruction, fps, task_id, frames, joint_positions, gripper_width, actions, image_shapes)


def write_raw_episode(
    folder: str | Path,
    front_frames: Sequence[np.ndarray],
    wrist_frames: Sequence[np.ndarray],
    joint_positions: np.ndarray,
    gripper_width: np.ndarray,
    actions: np.ndarray,
    instruction: str,
    fps: int,
    task_id: int | None = None,
) -> Path:
    """Write one episode in the raw layout: for capture scripts on a real robot, and for tests.

    Frames are HxWx3 uint8 RGB arrays, written as lossless PNGs; arrays are saved with the dtype given.
    Nothing else is checked here (tests write broken episodes on purpose): `load_raw_episode(folder)`
    validates the result exactly as the converter will.
    """
    folder = Path(folder)
    if (folder / "meta.json").exists():
        raise FileExistsError(f"{folder} already holds an episode")
    for camera, frames in zip(CAMERAS, (front_frames, wrist_frames), strict=True):
        (folder / camera).mkdir(parents=True, exist_ok=True)
        for index, frame in enumerate(frames):
            frame = np.asarray(frame)
            if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
                raise ValueError(f"{camera} frame {index} must be HxWx3 uint8, got {frame.dtype} {frame.shape}")
            Image.fromarray(frame).save(folder / camera / f"{index:06d}.png")
    np.save(folder / "joint_positions.npy", np.asarray(joint_positions))
    np.save(folder / "gripper_width.npy", np.asarray(gripper_width))
    np.save(folder / "actions.npy", np.asarray(actions))
    meta = {"instruction": instruction, "fps": fps, **({} if task_id is None else {"task_id": task_id})}
    (folder / "meta.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    return folder


def real_franka_features(image_shapes: dict[str, tuple[int, int, int]], use_videos: bool = True) -> dict:
    """The LeRobot feature spec of the converted dataset, given each camera's (H, W, 3)."""
    features = {f"observation.images.{camera}": camera_feature(image_shapes[camera], use_videos) for camera in CAMERAS}
    features["observation.state"] = vector_feature(STATE_NAMES)
    features["action"] = vector_feature(ACTION_NAMES)
    return features


@dataclass(frozen=True)
class ConvertedEpisode:
    folder: str
    episode_index: int
    frames: int
    instruction: str
    task_id: int | None


@dataclass(frozen=True)
class SkippedEpisode:
    folder: str
    reason: str


@dataclass
class ConversionReport:
    """What `convert_real_franka` wrote and what it left out, and why."""

    raw_root: Path
    out_root: Path
    repo_id: str
    fps: int | None = None
    converted: list[ConvertedEpisode] = field(default_factory=list)
    skipped: list[SkippedEpisode] = field(default_factory=list)

    @property
    def total_frames(self) -> int:
        return sum(episode.frames for episode in self.converted)

    def summary(self) -> str:
        total = len(self.converted) + len(self.skipped)
        lines = [f"converted {len(self.converted)} of {total} episodes from {self.raw_root}"]
        if self.converted:
            lines[0] += f" into {self.repo_id} at {self.out_root} ({self.total_frames} frames at {self.fps} fps)"
        if self.skipped:
            lines.append(f"skipped {len(self.skipped)}:")
            lines += [f"  {episode.folder}: {episode.reason}" for episode in self.skipped]
        return "\n".join(lines)


def _check_matches_dataset(episode: RawEpisode, fps: int, image_shapes: dict[str, tuple[int, int, int]]) -> None:
    """One LeRobot dataset has one fps and one frame size per camera: the first good episode sets them."""
    if episode.fps != fps:
        raise RawEpisodeError(f"{episode.folder.name}: fps {episode.fps} differs from the dataset's {fps}")
    for camera, shape in episode.image_shapes.items():
        if shape != image_shapes[camera]:
            raise RawEpisodeError(
                f"{episode.folder.name}: {camera} frames are {shape[1]}x{shape[0]} (WxH), "
                f"the dataset's are {image_shapes[camera][1]}x{image_shapes[camera][0]}"
            )


def _read_rgb(path: Path) -> np.ndarray:
    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))


def _add_episode(dataset: LeRobotDataset, episode: RawEpisode) -> None:
    def images_at(index: int) -> dict[str, np.ndarray]:
        return {camera: _read_rgb(paths[index]) for camera, paths in episode.frames.items()}

    add_episode(dataset, episode.instruction, episode.state, episode.actions, images_at)


def convert_real_franka(
    raw_root: str | Path,
    out_root: str | Path,
    repo_id: str = DEFAULT_REPO_ID,
    use_videos: bool = True,
    image_writer_threads: int = 4,
) -> ConversionReport:
    """Convert every good episode under `raw_root` into a new LeRobot v3 dataset at `out_root`.

    Bad episodes are listed in the report with their reason instead of stopping the run. Raises
    `FileNotFoundError` for a missing `raw_root`, `FileExistsError` for an existing `out_root` (LeRobot
    never writes into one) and `NoEpisodeConvertedError` when no episode is good, leaving nothing behind.
    """
    raw_root, out_root = Path(raw_root), Path(out_root)
    if not raw_root.is_dir():
        raise FileNotFoundError(f"raw recording folder {raw_root} does not exist")
    if out_root.exists():
        raise FileExistsError(f"{out_root} already exists; the converted dataset needs a new folder")
    report = ConversionReport(raw_root, out_root, repo_id)
    folders = sorted(path for path in raw_root.iterdir() if path.is_dir() and not path.name.startswith("."))
    dataset, image_shapes = None, {}
    try:
        for folder in tqdm(folders, desc=f"converting {raw_root.name}", unit="episode"):
            try:
                episode = load_raw_episode(folder)
                if dataset is not None:
                    _check_matches_dataset(episode, report.fps, image_shapes)
            except RawEpisodeError as error:
                report.skipped.append(SkippedEpisode(folder.name, str(error).removeprefix(f"{folder.name}: ")))
                continue
            if dataset is None:
                report.fps, image_shapes = episode.fps, episode.image_shapes
                dataset = LeRobotDataset.create(
                    repo_id,
                    fps=episode.fps,
                    features=real_franka_features(image_shapes, use_videos),
                    root=out_root,
                    robot_type=ROBOT_TYPE,
                    use_videos=use_videos,
                    image_writer_threads=image_writer_threads,
                )
            _add_episode(dataset, episode)
            report.converted.append(
                ConvertedEpisode(folder.name, len(report.converted), len(episode), episode.instruction, episode.task_id)
            )
    finally:
        # Also on an unexpected error: the episodes saved so far stay a readable dataset.
        if dataset is not None:
            dataset.finalize()
    if dataset is None:
        raise NoEpisodeConvertedError(report)
    return report


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The `convert-real-franka` options, for `lerobot-oci` to register as a subcommand."""
    parser.add_argument("--raw", type=Path, required=True, help="folder of raw episode folders (see the layout)")
    parser.add_argument("--root", type=Path, required=True, help="new folder for the LeRobot dataset")
    parser.add_argument("--repo-id", default=DEFAULT_REPO_ID, help=f"dataset repo id (default {DEFAULT_REPO_ID})")
    parser.add_argument(
        "--no-videos", dest="use_videos", action="store_false", help="store frames as PNG images, not mp4 video"
    )
    parser.add_argument(
        "--image-writer-threads", type=int, default=4, help="threads writing frames to disk (0: inline)"
    )


def run(args: argparse.Namespace) -> int:
    """0 when at least one episode was converted (skipped ones are listed), 1 when none was."""
    try:
        report = convert_real_franka(
            args.raw, args.root, args.repo_id, args.use_videos, image_writer_threads=args.image_writer_threads
        )
    except (FileNotFoundError, FileExistsError, NoEpisodeConvertedError) as error:
        print(f"convert-real-franka: {error}", file=sys.stderr)
        return 1
    print(report.summary())
    return 0
