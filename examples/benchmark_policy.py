"""Print OCI's cost on this machine at the Kitchen benchmark's settings: the training step, `select_action`,
and the Kitchen env's render and physics step beside it.

    .venv/bin/python examples/benchmark_policy.py [--amp] [--no-feature-reuse] [--msc-to-head-width] [--views 1]
        [--instructions 64]

Defaults are a benchmark cell's: one 128 px view, 9-d state and action, batch 64, feature reuse on the `tiny`
MLLM's embedding (8 tokens of width 192; random values stand in for it, which is all the policy sees), the
five tasks' augmented instructions (as in the fixed layout; `--instructions 64` gives every frame its own, as
episodes of the moved layout differ in their boxes), the frozen trunk's features cached (warm, as after the
first epoch) and the config's optimizer preset. `--amp` runs the step under bf16 autocast, as `lerobot-train
--policy.use_amp=true` does on a CPU; `--msc-to-head-width` times the leaner network of that switch
(`--policy.msc_to_head_width=true`). The MLLM itself is not part of these figures.

To compare with an older commit in one run, point PYTHONPATH at a worktree of it:
    git worktree add /tmp/before f949f70
    PYTHONPATH=/tmp/before .venv/bin/python examples/benchmark_policy.py; .venv/bin/python examples/benchmark_policy.py
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace

import numpy as np
import torch
from lerobot.configs import FeatureType, PolicyFeature
from tqdm import trange

import lerobot_oci
from lerobot_oci import AugmentedInstruction, OCIConfig, OCIPolicy, make_oci_pre_post_processors
from lerobot_oci.envs.kitchen.tasks import TASKS
from lerobot_oci.mllm import MLLMConfig

VIEWS = ("left", "right")
MLLM_TOKENS = 8
# Boxes like the tiny MLLM's answers on the left view: each task's object and the robotic arm.
OBJECT_BOXES = {
    "slide_cabinet": (0.412, 0.113, 0.598, 0.377),
    "hinge_cabinet": (0.102, 0.094, 0.387, 0.402),
    "light_switch": (0.305, 0.389, 0.367, 0.445),
    "bottom_burner": (0.523, 0.531, 0.586, 0.578),
    "microwave": (0.0, 0.398, 0.242, 0.684),
}
ROBOT_BOX = (0.445, 0.406, 0.734, 0.996)


def _instructions(n: int) -> list[str]:
    """n distinct augmented instructions, round-robin over the five tasks: the first five at the boxes above (the
    fixed layout, where a task's boxes are the same in every episode), the rest with the task object's box moved
    by whole pixels of a 128 px frame, as episodes of the moved layout differ."""
    tasks, texts = list(TASKS.items()), []
    for i in range(n):
        name, task = tasks[i % len(tasks)]
        shift = (i // len(tasks)) / 128
        box = tuple(min(1.0, c + shift) for c in OBJECT_BOXES[name])
        texts.append(AugmentedInstruction.from_boxes(task.instruction, {task.object_name: box}, ROBOT_BOX).to_text())
    return texts


def _config(args: argparse.Namespace) -> OCIConfig:
    cameras = [f"observation.images.{view}" for view in VIEWS[: args.views]]
    inputs = {key: PolicyFeature(FeatureType.VISUAL, (3, args.image_size, args.image_size)) for key in cameras}
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (9,))
    return OCIConfig(
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (9,))},
        device="cpu",
        use_feature_reuse=args.feature_reuse,  # on the default `tiny` MLLM's width
        cache_image_features=True,
        # Only when asked for: older commits (the "before" of a comparison) have no such field.
        **({"msc_to_head_width": True} if args.msc_to_head_width else {}),
    )


def _batch(config: OCIConfig, preprocessor, n: int, image_size: int, seed: int, instructions: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    tasks = _instructions(instructions)
    raw = {key: torch.rand(n, 3, image_size, image_size, generator=g) for key in config.image_features}
    raw["observation.state"] = torch.randn(n, 9, generator=g)
    raw["action"] = torch.randn(n, 9, generator=g)
    raw["task"] = [tasks[i % len(tasks)] for i in range(n)]
    batch = preprocessor(raw)
    if config.use_feature_reuse:
        batch["observation.mllm_embedding"] = torch.randn(n, MLLM_TOKENS, config.mllm_embedding_dim, generator=g)
    return batch


def _median_ms(values: list[float]) -> float:
    return 1000 * statistics.median(values)


def training_step(policy: OCIPolicy, batch: dict, steps: int, amp: bool) -> dict[str, float]:
    """Forward, backward and optimizer step, each timed; the first steps fill the trunk cache and are skipped."""
    policy.train()
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    forward, backward, update = [], [], []
    for step in trange(steps + 3, desc="training step"):
        start = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
            loss, _ = policy.forward(batch)
        forwarded = time.perf_counter()
        optimizer.zero_grad()
        loss.backward()
        backwarded = time.perf_counter()
        optimizer.step()
        if step >= 3:
            forward.append(forwarded - start)
            backward.append(backwarded - forwarded)
            update.append(time.perf_counter() - backwarded)
    totals = [f + b + u for f, b, u in zip(forward, backward, update, strict=True)]
    return {
        name: _median_ms(v)
        for name, v in zip(
            ("step", "forward", "backward", "optimizer"), (totals, forward, backward, update), strict=True
        )
    }


def select_action_ms(policy: OCIPolicy, batch: dict, steps: int, amp: bool) -> float:
    policy.reset()
    timings = []
    for _ in range(steps + 3):
        start = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
            policy.select_action(batch)
        timings.append(time.perf_counter() - start)
    return _median_ms(timings[3:])


def kitchen_env_ms(image_size: int, steps: int) -> dict[str, float] | None:
    """One view's render and one physics step (40 MuJoCo sub-steps) of the Kitchen env, or None without it."""
    try:
        from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv
    except ImportError:
        return None
    env = FrankaKitchenEnv(task="microwave", camera_views="left", image_size=image_size)
    env.reset(seed=0)
    render, physics = [], []
    for _ in range(steps):
        start = time.perf_counter()
        env.render_views()
        rendered = time.perf_counter()
        env._robot.step(np.zeros(9))  # physics only: step() would render again
        render.append(rendered - start)
        physics.append(time.perf_counter() - rendered)
    env.close()
    return {"render_view": _median_ms(render), "physics_step": _median_ms(physics)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--views", type=int, choices=(1, 2), default=1)
    parser.add_argument("--batch", type=int, default=64, help="training batch")
    parser.add_argument("--eval-batch", type=int, default=10, help="envs per lerobot-eval batch")
    parser.add_argument("--steps", type=int, default=20, help="timed training steps")
    parser.add_argument(
        "--instructions",
        type=int,
        default=5,
        help="distinct instructions in the training batch: 5 as in the fixed layout (the default), up to the batch "
        "for the moved layout, where each episode's boxes differ",
    )
    parser.add_argument("--no-feature-reuse", dest="feature_reuse", action="store_false")
    parser.add_argument("--amp", action="store_true", help="bf16 autocast (lerobot's --policy.use_amp=true)")
    parser.add_argument("--msc-to-head-width", action="store_true", help="the leaner MSC merges (its switch)")
    args = parser.parse_args()
    torch.manual_seed(0)
    config = _config(args)
    policy = OCIPolicy(config)
    # The timed instructions are augmented already: the plain pipeline only tokenises them (no MLLM call per batch).
    plain = replace(config, augment_instruction=False, mllm=MLLMConfig(backend="none"), use_feature_reuse=False)
    preprocessor, _ = make_oci_pre_post_processors(plain)
    trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    batch = _batch(config, preprocessor, args.batch, args.image_size, 0, args.instructions)
    train = training_step(policy, batch, args.steps, args.amp)
    act_one = select_action_ms(policy, _batch(config, preprocessor, 1, args.image_size, 1, 1), 50, args.amp)
    eval_batch = _batch(
        config, preprocessor, args.eval_batch, args.image_size, 2, min(args.instructions, args.eval_batch)
    )
    act_many = select_action_ms(policy, eval_batch, 20, args.amp)
    env = kitchen_env_ms(args.image_size, 30)

    print(f"code: {lerobot_oci.__file__}")
    print(
        f"machine: {torch.get_num_threads()} torch threads, cpu; {args.views} view(s) of {args.image_size} px, "
        f"feature reuse {args.feature_reuse}, bf16 autocast {args.amp}, MSC merged to head width "
        f"{args.msc_to_head_width}, {trainable / 1e6:.2f} M trainable"
    )
    print(
        f"training step (batch {args.batch}, {args.instructions} distinct instructions, warm trunk cache): "
        f"{train['step']:.1f} ms = forward "
        f"{train['forward']:.1f} + backward {train['backward']:.1f} + optimizer {train['optimizer']:.1f} "
        f"({args.batch / train['step'] * 1000:.0f} samples/s)"
    )
    print(
        f"select_action (excl. MLLM): {act_one:.1f} ms at batch 1, {act_many:.1f} ms at batch {args.eval_batch} "
        f"({act_many / args.eval_batch:.1f} ms per env)"
    )
    if env:
        print(f"kitchen env: render {env['render_view']:.1f} ms per view, physics step {env['physics_step']:.1f} ms")


if __name__ == "__main__":
    main()
