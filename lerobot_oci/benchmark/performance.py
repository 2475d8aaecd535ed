"""What a user pays at run time, measured on the benchmark's own checkpoints: the per-step `select_action`
latency with and without feature reuse, the first frame's latency (the MLLM's call included), training
throughput, and peak memory of a `lerobot-eval` run with and without offloading the MLLM."""

from __future__ import annotations

import os
import re
import statistics
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import psutil

from lerobot_oci.benchmark.budgets import LAYOUT_NOISE, Budget
from lerobot_oci.benchmark.cells import Cell, eval_command
from lerobot_oci.benchmark.rollout import EvalPipeline

PERFORMANCE_FILE = "performance.json"


def step_latency(checkpoint: Path, task: str, view: str, layout: str, image_size: int, steps: int) -> dict:
    """One episode through the same chain as `lerobot-eval`'s rollout, timing everything but the env: the first
    frame (MLLM, text encoder, policy) apart from the per-step figures (median and p95 over the rest)."""
    from lerobot_oci.envs.kitchen.config import KitchenEnvConfig

    env_config = KitchenEnvConfig(
        task=task, camera_views=view, image_size=image_size, layout_noise=LAYOUT_NOISE[layout], episode_length=steps
    )
    pipeline = EvalPipeline.load(checkpoint, env_config)
    env = env_config.create_envs(1)[env_config.type][0]
    pipeline.reset()
    observation, _ = env.reset(seed=[0])
    timings = []
    for _ in range(steps):
        start = time.perf_counter()
        action = pipeline.act(env, observation)
        timings.append(time.perf_counter() - start)
        observation, *_ = env.step(action)
    env.close()
    rest = sorted(timings[1:])
    return {
        "first_frame_ms": 1000 * timings[0],
        "step_median_ms": 1000 * statistics.median(rest),
        "step_p95_ms": 1000 * rest[int(0.95 * (len(rest) - 1))],
        "steps": steps,
    }


def peak_eval_memory(command: list[str], bin_dir: Path, log: Path) -> dict:
    """Run one `lerobot-eval` and sample its resident memory every 50 ms: the peak, in MiB."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    with log.open("w") as handle:
        process = subprocess.Popen(
            [str(bin_dir / command[0]), *command[1:]], stdout=handle, stderr=subprocess.STDOUT, env=env
        )
        watched, peak = psutil.Process(process.pid), 0
        while process.poll() is None:
            try:
                peak = max(peak, watched.memory_info().rss)
            except psutil.NoSuchProcess:
                break
            time.sleep(0.05)
    if process.returncode != 0:
        raise RuntimeError(f"lerobot-eval failed ({log}):\n{log.read_text()[-2000:]}")
    return {"peak_rss_mib": peak / 2**20}


def train_throughput(train_log: str, batch_size: int) -> float | None:
    """Samples per second from lerobot-train's logged update and data times (median over its log lines)."""
    update = [float(v) for v in re.findall(r"updt_s:([0-9.]+)", train_log)]
    data = [float(v) for v in re.findall(r"data_s:([0-9.]+)", train_log)]
    if not update:
        return None
    return batch_size / (statistics.median(update) + (statistics.median(data) if data else 0.0))


def summarise_throughput(records: list[dict]) -> dict:
    """Median training samples/s per variant over its cells."""
    per_variant: dict[str, list[float]] = {}
    for record in records:
        if record.get("train_samples_per_s"):
            per_variant.setdefault(record["cell"]["variant"], []).append(record["train_samples_per_s"])
    return {variant: float(np.median(values)) for variant, values in per_variant.items()}


def _first(records: list[dict], variant: str, backend: str | None = None) -> dict | None:
    found = [
        r for r in records if r["cell"]["variant"] == variant and (backend is None or r["cell"]["backend"] == backend)
    ]
    return min(found, key=lambda r: r["key"]) if found else None


def performance_report(budget: Budget, records: list[dict], out: Path, bin_dir: Path, steps: int = 30) -> dict:
    """Figures from the first OCI cell (feature reuse) and its no-feature-reuse twin (or the plain policy)."""
    report: dict = {"train_samples_per_s": summarise_throughput(records), "latency": {}, "eval_memory": {}}
    # Records carried over from another machine (a resumed run) have no checkpoint here.
    records = [r for r in records if Path(r["checkpoint"]).exists()]
    with_fr = _first(records, "oci")
    without_fr = (_first(records, "oci_no_fr", with_fr["cell"]["backend"]) if with_fr else None) or _first(
        records, "plain"
    )
    task = budget.tasks[0]
    for name, record in (("feature_reuse", with_fr), ("no_feature_reuse", without_fr)):
        if record is None:
            continue
        cell = record["cell"]
        figures = step_latency(Path(record["checkpoint"]), task, cell["view"], cell["layout"], budget.image_size, steps)
        report["latency"][name] = {"row": record["key"], "task": task, **figures}
    if with_fr is not None:
        cell = Cell(**with_fr["cell"])
        short = replace(budget, tasks=(task,), eval_episodes=2, eval_batch_size=1)
        for offload in (False, True):
            folder = out / "performance" / f"eval_offload_{str(offload).lower()}"
            folder.parent.mkdir(parents=True, exist_ok=True)
            command = eval_command(cell, short, Path(with_fr["checkpoint"]), folder, "cpu")
            command.append(f"--policy.mllm.offload_after_episode_start={str(offload).lower()}")
            report["eval_memory"][f"offload_{str(offload).lower()}"] = {
                "row": with_fr["key"],
                **peak_eval_memory(command, bin_dir, folder.with_suffix(".log")),
            }
    return report
