"""Record scripted-expert demonstrations of the Kitchen tasks as a LeRobot v3 dataset.

Only strictly successful episodes are kept (rejection sampling over seeds). Episodes are written round-robin
over the tasks (episode `r * n_tasks + t` is the r-th demonstration of task t), so LeRobot's
`--dataset.episodes='[0, ..., 10 * n_tasks - 1]'` selects the first 10 demonstrations of every task. Beside
LeRobot's own metadata, `meta/kitchen_recording.json` keeps, per episode, its task, seed, kitchen offset and
the first frame's ground-truth boxes in every view (for MLLM labels), and `meta/first_environment_states.json`
the first frame's `environment_state` (what the `sim` backend annotates from).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import platform
import signal
import sys
import threading
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from lerobot.datasets import LeRobotDataset
from tqdm import tqdm

from lerobot_oci.data.features import add_episode, camera_feature, vector_feature
from lerobot_oci.envs.kitchen.cameras import resolve_camera_views
from lerobot_oci.envs.kitchen.constants import KITCHEN_FPS
from lerobot_oci.envs.kitchen.state import write_first_environment_states
from lerobot_oci.envs.kitchen.tasks import TASKS, resolve_tasks

DEFAULT_REPO_ID = "local/kitchen"
RECORDING_FILE = "meta/kitchen_recording.json"
JOINT_NAMES = [*(f"joint_{i}" for i in range(1, 8)), "finger_left", "finger_right"]
SEEDS_PER_TASK = 100_000


@dataclass
class Episode:
    """One expert episode: every view's frames, the states the expert saw and the actions it took."""

    task: str
    instruction: str
    seed: int
    frames: dict[str, np.ndarray]
    states: np.ndarray
    actions: np.ndarray
    kitchen_offset: list[float]
    first_environment_state: list[float]
    first_boxes: dict[str, dict[str, list[float]]]
    regrasps: int = 0
    """How often the expert grasped a handle again after it slipped out (only episodes with slips have any)."""

    def images_at(self, index: int) -> dict[str, np.ndarray]:
        return {view: images[index] for view, images in self.frames.items()}


@dataclass
class RecordingReport:
    """What was kept, how many attempts it took per task, and where it went."""

    root: str
    repo_id: str
    settings: dict
    attempts: dict[str, int] = field(default_factory=dict)
    kept: dict[str, int] = field(default_factory=dict)
    rejected_seeds: dict[str, list[int]] = field(default_factory=dict)
    episodes: list[dict] = field(default_factory=list)

    def summary(self) -> str:
        lines = [f"wrote {len(self.episodes)} episodes to {self.root} ({self.repo_id})"]
        for task, kept in self.kept.items():
            attempts = self.attempts[task]
            regrasped = sum(e["regrasps"] > 0 for e in self.episodes if e["task"] == task)
            again = f", {regrasped} with a handle grasped again" if regrasped else ""
            lines.append(f"  {task}: kept {kept} of {attempts} expert attempts ({100 * kept / attempts:.0f} %){again}")
        return "\n".join(lines)


_worker_env = None
_worker_expert = None
_worker_perturbation: dict[str, float] = {}  # the rollouts' `action_noise` and `slip_rate` (see `expert.rollout`)
RECOVERY_HORIZON = 1.5
"""With slips, an episode may take this many times its task's horizon: a re-grasp costs 10-40 steps."""


def _init_worker(env_kwargs: dict, perturbation: dict[str, float]) -> None:
    """Each worker process builds its own simulator and renderer once."""
    global _worker_env, _worker_expert, _worker_perturbation
    _worker_perturbation = perturbation
    from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv
    from lerobot_oci.envs.kitchen.expert import ScriptedExpert

    _worker_env = FrankaKitchenEnv(**env_kwargs)
    _worker_expert = ScriptedExpert(_worker_env, regrasp=perturbation["slip_rate"] > 0)


def _record_one(job: tuple[str, int]) -> Episode | None:
    """Run the expert on (task, seed) in this worker; the episode if it succeeded, else None."""
    from lerobot_oci.envs.kitchen.expert import rollout

    task, seed = job
    env = _worker_env
    frames: dict[str, list[np.ndarray]] = {view: [] for view in env.view_names}
    states, actions = [], []
    first: dict = {}

    def keep(observation: dict, action: np.ndarray) -> None:
        if not first:
            first["state"] = [float(x) for x in observation["environment_state"]]
            first["boxes"] = {view: {k: v.tolist() for k, v in env.object_boxes(view).items()} for view in frames}
        for view, image in observation["pixels"].items():
            frames[view].append(image)
        states.append(observation["agent_pos"])
        actions.append(action)

    horizon = _recording_horizon([task], _worker_perturbation["slip_rate"])
    success, _ = rollout(env, _worker_expert, seed, task=task, on_step=keep, horizon=horizon, **_worker_perturbation)
    if not success:
        return None
    return Episode(
        task=task,
        instruction=env.task_description,
        seed=seed,
        frames={view: np.stack(images) for view, images in frames.items()},
        states=np.stack(states).astype(np.float32),
        actions=np.stack(actions).astype(np.float32),
        kitchen_offset=[float(x) for x in env.kitchen_offset],
        first_environment_state=first["state"],
        first_boxes=first["boxes"],
        regrasps=_worker_expert.regrasps,
    )


def _recording_horizon(tasks: list[str], slip_rate: float) -> int | None:
    """The longest a recorded episode of these tasks may take: their own horizon (None) unless it may slip."""
    if slip_rate <= 0:
        return None
    return math.ceil(RECOVERY_HORIZON * max(TASKS[task].max_episode_steps for task in tasks))


def kitchen_features(views: list[str], image_size: int, use_videos: bool = True) -> dict:
    """The dataset's features: one camera per view, the 9 joint positions, the 9-d action."""
    features = {f"observation.images.{view}": camera_feature((image_size, image_size, 3), use_videos) for view in views}
    features["observation.state"] = vector_feature(JOINT_NAMES)
    features["action"] = vector_feature([f"{name}_delta" for name in JOINT_NAMES])
    return features


def record_kitchen(
    root: str | Path,
    tasks: str = "all",
    episodes_per_task: int = 25,
    repo_id: str = DEFAULT_REPO_ID,
    camera_views: str = "left,right",
    image_size: int = 128,
    layout_noise: float = 0.0,
    action_noise: float = 0.0,
    slip_rate: float = 0.0,
    seed: int = 0,
    workers: int = 2,
    max_attempts_per_episode: int = 4,
    use_videos: bool = True,
) -> RecordingReport:
    """Record `episodes_per_task` successful expert episodes of every task into a new dataset at `root`.

    `action_noise` > 0 records DART-style (see `expert.rollout`): the arm executes the expert's action plus
    noise, the dataset keeps the expert's action, so the demonstrations include corrections. `slip_rate` > 0
    has that share of the episodes pushed once while holding the handle, so some show it re-grasped (and may
    take up to `RECOVERY_HORIZON` times their task's horizon)."""
    task_list = [task.name for task in resolve_tasks(tasks)]
    views = resolve_camera_views(camera_views)
    if episodes_per_task < 1:
        raise ValueError("episodes_per_task must be at least 1")
    if action_noise < 0:
        raise ValueError(f"action_noise is a standard deviation, so it cannot be negative (got {action_noise})")
    if not 0 <= slip_rate <= 1:
        raise ValueError(f"slip_rate is the share of episodes that slip, between 0 and 1 (got {slip_rate})")
    root = Path(root)
    if root.exists():
        raise FileExistsError(f"{root} already exists; LeRobot datasets are created in a new folder")
    settings = {
        "tasks": task_list,
        "episodes_per_task": episodes_per_task,
        "camera_views": views,
        "image_size": image_size,
        "layout_noise": layout_noise,
        "action_noise": action_noise,
        "slip_rate": slip_rate,
        "seed": seed,
        "command": " ".join(sys.argv),
        "python": platform.python_version(),
    }
    report = RecordingReport(root=str(root), repo_id=repo_id, settings=settings)
    env_kwargs = {
        "task": "all",
        "camera_views": views,
        "image_size": image_size,
        "layout_noise": layout_noise,
        "episode_length": _recording_horizon(task_list, slip_rate),
    }
    perturbation = {"action_noise": action_noise, "slip_rate": slip_rate}
    dataset = LeRobotDataset.create(
        repo_id,
        fps=KITCHEN_FPS,
        features=kitchen_features(views, image_size, use_videos),
        root=root,
        robot_type="franka",
        use_videos=use_videos,
    )
    next_seed = {task: seed * 1_000 * SEEDS_PER_TASK + i * SEEDS_PER_TASK for i, task in enumerate(task_list)}
    ready: dict[str, deque[Episode]] = {task: deque() for task in task_list}
    report.attempts = dict.fromkeys(task_list, 0)
    report.kept = dict.fromkeys(task_list, 0)
    report.rejected_seeds = {task: [] for task in task_list}
    first_states: dict[int, list[float]] = {}
    context = multiprocessing.get_context("spawn")
    progress = tqdm(total=episodes_per_task * len(task_list), desc="recording Kitchen demonstrations", unit="ep")
    # A SIGTERM (kill, a timeout) would end this process without leaving the pool's `with`, and its workers
    # would go on recording for nobody; as an exception it leaves the `with`, which terminates them.
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous_handler = signal.signal(signal.SIGTERM, _exit_on_sigterm) if in_main_thread else None
    try:
        with context.Pool(workers, initializer=_init_worker, initargs=(env_kwargs, perturbation)) as pool:
            while any(report.kept[t] + len(ready[t]) < episodes_per_task for t in task_list):
                jobs = []
                for task in task_list:
                    missing = episodes_per_task - report.kept[task] - len(ready[task])
                    if report.attempts[task] >= max_attempts_per_episode * episodes_per_task and missing > 0:
                        raise RuntimeError(
                            f"the expert succeeded on only {report.kept[task] + len(ready[task])} of "
                            f"{report.attempts[task]} {task} attempts; see the seeds in the report"
                        )
                    for _ in range(min(max(missing, 0), workers)):
                        jobs.append((task, next_seed[task]))
                        next_seed[task] += 1
                for (task, job_seed), episode in zip(jobs, pool.map(_record_one, jobs), strict=True):
                    report.attempts[task] += 1
                    if episode is None:
                        report.rejected_seeds[task].append(job_seed)
                    else:
                        ready[task].append(episode)
                while all(ready[t] for t in task_list):
                    for task in task_list:
                        episode = ready[task].popleft()
                        add_episode(dataset, episode.instruction, episode.states, episode.actions, episode.images_at)
                        report.kept[task] += 1
                        first_states[len(report.episodes)] = episode.first_environment_state
                        report.episodes.append(_episode_record(len(report.episodes), episode))
                        progress.update()
                progress.set_postfix(rejected=sum(len(s) for s in report.rejected_seeds.values()))
    finally:
        progress.close()
        dataset.finalize()
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous_handler)
    (root / RECORDING_FILE).write_text(json.dumps(asdict(report), indent=1))
    write_first_environment_states(root, first_states)
    return report


def recorded_episodes(root: Path) -> dict[int, dict]:
    """The recorder's report of each episode of the dataset at `root` (task, instruction, seed, kitchen offset,
    first boxes), keyed by episode index. Only datasets this recorder made have one; others get a one-line error."""
    path = root / RECORDING_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path}: missing; only datasets made by lerobot-oci record-kitchen carry it")
    return {e["episode_index"]: e for e in json.loads(path.read_text())["episodes"]}


def _exit_on_sigterm(signum: int, frame) -> None:
    raise SystemExit(128 + signum)


def _episode_record(index: int, episode: Episode) -> dict:
    return {
        "episode_index": index,
        "task": episode.task,
        "instruction": episode.instruction,
        "seed": episode.seed,
        "length": len(episode.actions),
        "kitchen_offset": episode.kitchen_offset,
        "first_boxes": episode.first_boxes,
        "regrasps": episode.regrasps,
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tasks", default="all", help="'all' or a comma-separated list of Kitchen task names")
    parser.add_argument("--episodes-per-task", type=int, default=25)
    parser.add_argument("--root", type=Path, required=True, help="new folder for the LeRobot dataset")
    parser.add_argument("--repo-id", default=DEFAULT_REPO_ID)
    parser.add_argument("--camera-views", default="left,right")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--layout-noise", type=float, default=0.0, help="move the kitchen by up to ± this (m)")
    parser.add_argument(
        "--action-noise",
        type=float,
        default=0.0,
        help="record DART-style: add N(0, this) to the arm's executed actions, keep the expert's (e.g. 0.1)",
    )
    parser.add_argument(
        "--slip-rate",
        type=float,
        default=0.0,
        help="push the arm once in this share of the episodes while it holds the handle, so some show a re-grasp",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--images", action="store_true", help="store frames as PNG images, not video (faster to read in training)"
    )


def run(args: argparse.Namespace) -> int:
    """0 when every episode was recorded; 1 with one line when a setting cannot work (nothing is written)."""
    try:
        report = record_kitchen(
            root=args.root,
            tasks=args.tasks,
            episodes_per_task=args.episodes_per_task,
            repo_id=args.repo_id,
            camera_views=args.camera_views,
            image_size=args.image_size,
            layout_noise=args.layout_noise,
            action_noise=args.action_noise,
            slip_rate=args.slip_rate,
            seed=args.seed,
            workers=args.workers,
            use_videos=not args.images,
        )
    except (ValueError, FileExistsError) as error:
        print(f"record-kitchen: {error}", file=sys.stderr)
        return 1
    print(report.summary())
    return 0
