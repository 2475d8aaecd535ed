"""Where a checkpoint's Kitchen rollouts fail: per episode, how far the task's joint got towards strict success,
and when it first moved, beside the scripted expert from the same seed.

A failure whose joint never moved missed the approach or the grasp; one that moved and stopped short either
let go of the handle (the gripper ends far from it; fingers closed on nothing: it slipped out of them) or stalled
holding it; all take the whole horizon. The expert shows when the grasp is due (it reads the simulator's state,
so it is the reference, not a rival). The rollouts go through `lerobot-eval`'s own chain
(`lerobot_oci/benchmark/rollout.py`), from the benchmark's evaluation seeds (`EVAL_SEED` onwards; from 100000
before 2026-12-17).

    RUN=outputs/benchmark_standard/runs/plain-none-moved-left-25demos-seed0
    .venv/bin/python examples/probe_rollout_failures.py --checkpoint $RUN/train/checkpoints/last/pretrained_model \\
        --tasks bottom_burner,microwave --layout-noise 0.05 --episodes 20

`--json` keeps every episode with its per-step finger command and finger opening. `--episode-length N` lets
every episode run for N steps instead of its task's horizon (`tasks.py`): the summary then also counts the
successes that came only after that horizon, which tells a policy that is slow from one that is lost.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from lerobot_oci.benchmark.cells import EVAL_SEED
from lerobot_oci.benchmark.provenance import provenance
from lerobot_oci.benchmark.rollout import EvalPipeline
from lerobot_oci.envs.kitchen.config import KitchenEnvConfig
from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv
from lerobot_oci.envs.kitchen.expert import (
    ARM_ONLY,
    EMPTY_GRIP,
    FINGER_OPEN,
    ScriptedExpert,
    finger_opening,
    rollout,
)
from lerobot_oci.envs.kitchen.kinematics import END_EFFECTOR_SITE
from lerobot_oci.envs.kitchen.tasks import TASKS

MOVED = 0.05
"""A joint counts as moved once it has gone 5 % of the way from its start to the success threshold."""


def progress(position: float, start: float, threshold: float) -> float:
    """How far the task's joint has gone from its start towards the threshold: 0 at the start, 1 at success."""
    return (position - start) / (threshold - start)


HOLDING = 0.03
"""A gripper that ends within this many metres of the expert's distance to the handle's site (the expert holds
the handle at the end; the site is a few centimetres from where the fingers close) still holds the handle."""


OPEN_GRIP = FINGER_OPEN - 0.001
"""A finger joint above this is open (within 1 mm of where the expert opens them): fingers that end so at the
handle never closed on it, so they do not count as holding it."""


def gap_to_handle(env: FrankaKitchenEnv) -> float:
    """Metres from the gripper (the `end_effector` site) to the current task's handle site."""
    gripper = env.data.site(END_EFFECTOR_SITE).xpos
    return float(np.linalg.norm(gripper - env.data.site(env.current_task.handle_site).xpos))


def first_move(trace: list[float]) -> int | None:
    return next((step for step, value in enumerate(trace) if value > MOVED), None)


def policy_episode(pipeline: EvalPipeline, env_config: KitchenEnvConfig, seed: int, threshold: float) -> dict:
    # A fresh single-env vector env per episode: the vector env's autoreset would otherwise start the next
    # episode inside `step` when one ends, and the trace would mix two episodes.
    env = env_config.create_envs(1)[env_config.type][0]
    kitchen = env.envs[0].unwrapped
    pipeline.reset()
    observation, _ = env.reset(seed=[seed])
    start, trace, success = kitchen.joint_position(), [], False
    grip = {"finger_command": [], "finger_opening": []}  # per step: the policy's command, then the opening it left
    for _ in range(kitchen.horizon):
        action = pipeline.act(env, observation)
        observation, _, terminated, truncated, _ = env.step(action)
        # The vector env resets an ended episode only at the next step, so its last state is still there.
        trace.append(progress(kitchen.joint_position(), start, threshold))
        grip["finger_command"].append(round(float(action[0, ARM_ONLY]), 3))
        grip["finger_opening"].append(round(finger_opening(kitchen.data), 4))
        if terminated[0] or truncated[0]:
            success = bool(terminated[0])
            break
    gap = gap_to_handle(kitchen)
    env.close()
    return {"success": success, "steps": len(trace), "trace": trace, "gap_to_handle": gap, **grip}


def expert_episode(env: FrankaKitchenEnv, expert: ScriptedExpert, seed: int, threshold: float) -> dict:
    # `rollout` shows each frame before its step: the joint at the start and before every step, then the end.
    positions = []
    success, steps = rollout(env, expert, seed, on_step=lambda *_: positions.append(env.joint_position()))
    positions.append(env.joint_position())
    trace = [progress(position, positions[0], threshold) for position in positions[1:]]
    return {"success": success, "steps": steps, "trace": trace, "gap_to_handle": gap_to_handle(env)}


def probe_task(
    checkpoint: Path, task: str, episodes: int, layout_noise: float, view: str, episode_length: int | None = None
) -> list[dict]:
    threshold = TASKS[task].success_threshold
    env_config = KitchenEnvConfig(
        task=task, camera_views=view, image_size=128, layout_noise=layout_noise, episode_length=episode_length
    )
    pipeline = EvalPipeline.load(checkpoint, env_config)
    # The expert needs no pictures: a small render keeps it cheap and does not change the physics.
    expert_env = FrankaKitchenEnv(task=task, camera_views=view, image_size=32, layout_noise=layout_noise)
    expert = ScriptedExpert(expert_env)
    rows = []
    for seed in range(EVAL_SEED, EVAL_SEED + episodes):
        policy = policy_episode(pipeline, env_config, seed, threshold)
        reference = expert_episode(expert_env, expert, seed, threshold)
        rows.append(
            {
                "seed": seed,
                "success": policy["success"],
                "steps": policy["steps"],
                "max_progress": max(policy["trace"]),
                "gap_to_handle_at_end": round(policy["gap_to_handle"], 4),
                "expert_gap_to_handle_at_end": round(reference["gap_to_handle"], 4),
                "finger_opening_at_end": policy["finger_opening"][-1],
                "finger_command": policy["finger_command"],
                "finger_opening": policy["finger_opening"],
                "first_move": first_move(policy["trace"]),
                "expert_first_move": first_move(reference["trace"]),
                "expert_steps": reference["steps"],
            }
        )
    expert_env.close()
    return rows


def summary(rows: list[dict], horizon: int) -> dict:
    """The episodes' outcomes; `horizon` is the task's own step limit, which a longer `--episode-length` passes."""
    failed = [row for row in rows if not row["success"]]
    unmoved = [row for row in failed if row["first_move"] is None]
    stalled = [row for row in failed if row["first_move"] is not None]
    return {
        "episodes": len(rows),
        "successes": len(rows) - len(failed),
        "successes_after_the_horizon": sum(row["success"] and row["steps"] > horizon for row in rows),
        "never_moved": len(unmoved),
        "moved_and_stopped_short": len(stalled),
        "stopped_short_holding_the_handle": sum(
            row["gap_to_handle_at_end"] - row["expert_gap_to_handle_at_end"] < HOLDING
            and EMPTY_GRIP <= row["finger_opening_at_end"] < OPEN_GRIP
            for row in stalled
        ),
        "stopped_short_fingers_closed_on_nothing": sum(row["finger_opening_at_end"] < EMPTY_GRIP for row in stalled),
        "stopped_short_fingers_open": sum(row["finger_opening_at_end"] >= OPEN_GRIP for row in stalled),
        "stopped_short_progress": sorted(round(row["max_progress"], 2) for row in stalled),
        "first_move_delay_vs_expert": sorted(
            row["first_move"] - row["expert_first_move"] for row in rows if row["first_move"] is not None
        ),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True, help="a checkpoint's pretrained_model folder")
    parser.add_argument("--tasks", default="bottom_burner,microwave")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--layout-noise", type=float, default=0.0)
    parser.add_argument("--view", default="left")
    parser.add_argument("--episode-length", type=int, default=None, help="steps per episode (default: the task's)")
    parser.add_argument("--json", type=Path, default=None, help="also write every episode here")
    args = parser.parse_args()
    tasks = {
        task: probe_task(args.checkpoint, task, args.episodes, args.layout_noise, args.view, args.episode_length)
        for task in args.tasks.split(",")
    }
    summaries = {task: summary(rows, TASKS[task].max_episode_steps) for task, rows in tasks.items()}
    print(
        "| task | successes (after the task's horizon) | failed, joint never moved "
        "| failed, moved and stopped short (how far) | holding | fingers closed on nothing | fingers open |"
    )
    print("|---|---|---|---|---|---|---|")
    for task, row in summaries.items():
        print(
            f"| {task} | {row['successes']}/{row['episodes']} ({row['successes_after_the_horizon']}) "
            f"| {row['never_moved']} "
            f"| {row['moved_and_stopped_short']} ({', '.join(f'{p:.2f}' for p in row['stopped_short_progress'])}) "
            f"| {row['stopped_short_holding_the_handle']} | {row['stopped_short_fingers_closed_on_nothing']} "
            f"| {row['stopped_short_fingers_open']} |"
        )
    if args.json:
        report = {task: {"summary": summaries[task], "episodes": rows} for task, rows in tasks.items()}
        run = {"checkpoint": str(args.checkpoint), "episode_length": args.episode_length, "tasks": report}
        args.json.write_text(json.dumps({**provenance(), **run}, indent=1))


if __name__ == "__main__":
    main()
