"""What the MLLM costs per episode: first-frame latency (median over frames) and resident memory with and
without `offload_after_episode_start`, through the same processor step `lerobot-eval` runs.

Each setting runs in a fresh process over the same frames. The figure for offloading is how much lower the
resident memory is after the first frame with offload on than with it off, as a share of the weights
(transformers maps safetensors weights from disk, so they become resident when a forward pass touches them).

    .venv/bin/python examples/benchmark_mllm.py                                  # random-weight LLaVA (~0.4 GB)
    .venv/bin/python examples/benchmark_mllm.py --backend llava --model llava-hf/llava-1.5-7b-hf --device cuda

Without `--model` it builds a LLaVA of the paper's structure with random weights (no download possible here):
its answers are noise, so every episode falls back to the plain instruction, but loading, generating
`--max-new-tokens` tokens, offloading and reloading cost what they cost for a model of that size.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing
import os
import statistics
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from lerobot.processor import create_transition

from lerobot_oci.benchmark.provenance import provenance
from lerobot_oci.episodes import start_rollout
from lerobot_oci.mllm import MLLMConfig
from lerobot_oci.processor_oci import InstructionAugmentationStep

# The random-weight LLaVA builder is a test fixture, kept with the tests and never shipped in the package.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from random_llava import save_random_llava

INSTRUCTION = "open the microwave door"


def resident_bytes() -> int:
    """This process's resident set size (Linux)."""
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def kitchen_frames(n: int, size: int) -> list[np.ndarray]:
    from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv

    env = FrankaKitchenEnv(task="microwave", camera_views="left", image_size=size, layout_noise=0.05)
    try:
        return [env.reset(seed=seed)[0]["pixels"]["left"] for seed in range(n)]
    finally:
        env.close()


def first_frame(step: InstructionAugmentationStep, image: np.ndarray) -> float:
    """Start a rollout and augment its first frame; seconds taken."""
    start_rollout()
    images = torch.as_tensor(image).permute(2, 0, 1)[None].float() / 255
    transition = create_transition(
        observation={"observation.images.left": images}, complementary_data={"task": [INSTRUCTION]}
    )
    start = time.perf_counter()
    step(transition)
    return time.perf_counter() - start


def measure(config: MLLMConfig, frames: list[np.ndarray]) -> dict:
    """Run in a fresh process: the step over every frame, each frame a new episode's first. (A random-weight
    model's answers all fall back to the plain instruction; they are counted, not logged.)"""
    logging.getLogger("lerobot_oci.processor_oci").setLevel(logging.ERROR)
    step = InstructionAugmentationStep(mllm=asdict(config))
    latencies = [first_frame(step, frame) for frame in frames]
    step._backend.load_weights()
    weights = step._backend.weight_bytes
    if config.offload_after_episode_start:
        step._backend.offload()
    result = {
        "offload": config.offload_after_episode_start,
        "weight_bytes": weights,
        "rss_after_first_frame": resident_bytes(),
        "first_frame_s_median": statistics.median(latencies),
        "first_frame_s_max": max(latencies),
        "fallbacks": step.fallbacks,
        "calls": step.calls,
    }
    if config.device.startswith("cuda"):
        result["cuda_allocated_after_first_frame"] = torch.cuda.memory_allocated()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backend", default="llava", choices=["llava", "qwen2_5_vl", "florence2"])
    parser.add_argument("--model", default=None, help="Hub id or local folder (default: random-weight LLaVA)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--max-new-tokens", type=int, default=32)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args()
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        model = args.model
        if model is None:
            if args.backend != "llava":
                parser.error("without --model only the random-weight llava is built")
            model = str(save_random_llava(Path(tmp) / "llava", image_size=224, patch_size=14, vision_hidden_size=256,
                                          vision_layers=4, text_hidden_size=1024, text_layers=8))  # fmt: skip
        frames = kitchen_frames(args.frames, 224)
        results = []
        for offload in (False, True):
            config = MLLMConfig(backend=args.backend, model=model, device=args.device,
                                max_new_tokens=args.max_new_tokens, offload_after_episode_start=offload)  # fmt: skip
            with multiprocessing.get_context("spawn").Pool(1) as pool:
                results.append(pool.apply(measure, (config, frames)))
    mib = 2**20
    kept, offloaded = results
    drop = kept["rss_after_first_frame"] - offloaded["rss_after_first_frame"]
    print(f"backend {args.backend}, model {args.model or 'random-weight LLaVA (paper structure, 8x1024 LLaMA)'}, "
          f"device {args.device}, {args.frames} first frames, {args.max_new_tokens} new tokens each")  # fmt: skip
    for r in results:
        print(
            f"offload={r['offload']!s:5}  resident after the first frame {r['rss_after_first_frame'] / mib:7.1f} MiB  "
            f"first frame median {1000 * r['first_frame_s_median']:.0f} ms (max {1000 * r['first_frame_s_max']:.0f} "
            f"ms)  calls {r['calls']}, fallbacks {r['fallbacks']}"
        )
    print(
        f"weights {kept['weight_bytes'] / mib:.1f} MiB; offloading leaves {drop / mib:.1f} MiB less resident after "
        f"the first frame = {100 * drop / kept['weight_bytes']:.0f} % of the weights (target >= 80 %)"
    )
    if args.json:
        args.json.write_text(
            json.dumps({**provenance(), "args": vars(args) | {"json": str(args.json)}, "results": results}, indent=1)
        )


if __name__ == "__main__":
    main()
