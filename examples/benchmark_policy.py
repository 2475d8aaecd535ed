"""Print OCI's cost on this machine: select_action latency, training throughput, parameter counts.

    .venv/bin/python examples/benchmark_policy.py [--image-size 128] [--steps 200] [--feature-reuse]

Uses the embedded defaults (ImageNet EfficientNet-Lite0 + all-MiniLM-L6-v2), two camera views, 9-d state
and action, batch 1 for latency. The MLLM is not part of these figures (backend `none`); with
`--feature-reuse` a random embedding stands in for the MLLM's cached one, which is what the policy sees.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from lerobot.configs import FeatureType, PolicyFeature
from tqdm import trange

from lerobot_oci import OCIConfig, OCIPolicy, make_oci_pre_post_processors
from lerobot_oci.modeling_oci import OBS_MLLM_EMBEDDING

CAMERAS = ("observation.images.left", "observation.images.right")


def _config(image_size: int, feature_reuse: bool) -> OCIConfig:
    inputs = {key: PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)) for key in CAMERAS}
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (9,))
    return OCIConfig(
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (9,))},
        device="cpu",
        use_feature_reuse=feature_reuse,
    )


def _raw_batch(n: int, image_size: int) -> dict:
    batch = {key: torch.rand(n, 3, image_size, image_size) for key in CAMERAS}
    batch["observation.state"] = torch.randn(n, 9)
    batch["action"] = torch.randn(n, 9)
    batch["task"] = ["open the microwave"] * n
    return batch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--train-batch", type=int, default=32)
    parser.add_argument("--train-steps", type=int, default=20)
    parser.add_argument("--feature-reuse", action="store_true")
    args = parser.parse_args()
    torch.manual_seed(0)
    config = _config(args.image_size, args.feature_reuse)
    policy = OCIPolicy(config)
    preprocessor, _ = make_oci_pre_post_processors(config)

    def with_embedding(batch: dict) -> dict:
        if args.feature_reuse:
            batch[OBS_MLLM_EMBEDDING] = torch.randn(len(batch["task"]), config.mllm_embedding_dim)
        return batch

    trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in policy.parameters() if not p.requires_grad)

    policy.reset()
    step_batch = with_embedding(preprocessor(_raw_batch(1, args.image_size)))
    for _ in range(5):
        policy.select_action(step_batch)
    latencies = []
    for _ in trange(args.steps, desc="select_action"):
        start = time.perf_counter()
        policy.select_action(step_batch)
        latencies.append(time.perf_counter() - start)

    policy.train()
    optimizer = torch.optim.AdamW([p for g in policy.get_optim_params() for p in g["params"]], lr=1e-4)
    train_batch = with_embedding(preprocessor(_raw_batch(args.train_batch, args.image_size)))
    elapsed = 0.0
    for step in trange(args.train_steps + 2, desc="train step"):
        start = time.perf_counter()
        loss, _ = policy.forward(train_batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step >= 2:
            elapsed += time.perf_counter() - start

    latencies.sort()
    print(f"machine: {torch.get_num_threads()} torch threads, device cpu, image {args.image_size}px x 2 views")
    print(f"feature reuse: {args.feature_reuse}")
    print(
        f"select_action latency (batch 1, excl. MLLM): median {statistics.median(latencies) * 1e3:.1f} ms, "
        f"p95 {latencies[int(0.95 * len(latencies))] * 1e3:.1f} ms over {args.steps} steps"
    )
    print(
        f"training throughput: {args.train_batch * args.train_steps / elapsed:.1f} samples/s "
        f"(batch {args.train_batch}, forward + backward + AdamW step)"
    )
    print(f"parameters: {trainable / 1e6:.2f} M trainable, {frozen / 1e6:.2f} M frozen")


if __name__ == "__main__":
    main()
