"""How well the embedded `tiny` MLLM grounds instructions on scenes it never saw, against the `sim` ceiling.

    .venv/bin/python examples/benchmark_tiny_mllm.py --model outputs/tiny_mllm/model \
        [--heldout outputs/tiny_mllm/data/heldout]

Two held-out conditions:
- `env`: frames exactly as `lerobot-eval --env.type=kitchen --env.layout_noise=0.05` renders them (fixed cameras,
  unseen seeds, kitchen moved), with instructions in held-out wordings; `sim` runs here too (it is exact by
  construction: the ceiling).
- `randomised` (with `--heldout`): a `make-tuning-data --randomise 1 --held-out-wordings` set of unseen seeds (cameras
  jittered, lights, object states and the kettle drawn). `sim` cannot run there: the scene state it reads does not
  include the jittered camera.

Printed per backend and condition: mean IoU of the referred object's box (0 for an unusable answer), direction
accuracy, the share of answers that parse, the share that keep the user's words, and the median latency of one
augmentation (CPU); then, for the `tiny` rows, the direction accuracy of each (object, view) pair that is not
perfect, and how many of its cases have each true direction (where one pair sits on a sector boundary, its
truth is split and its errors concentrate).
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from lerobot_oci.benchmark.provenance import provenance
from lerobot_oci.envs.kitchen.tasks import TASKS
from lerobot_oci.instruction import ROBOT_NAME, AugmentedInstruction, box_iou
from lerobot_oci.mllm import MLLMConfig, make_backend
from lerobot_oci.mllm.answers import ask_backend
from lerobot_oci.mllm.tuning_data import ParaphraseGrammar, load_tuning_samples

TARGETS = {"mean_iou": 0.70, "direction_accuracy": 0.95, "parse_rate": 0.99}


def env_cases(n_scenes: int, seed: int) -> list[dict]:
    """Kitchen frames as the eval env renders them, with the truth boxes and a held-out wording each."""
    from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv

    grammar, rng = ParaphraseGrammar.load(), random.Random(seed)
    env = FrankaKitchenEnv(task="all", image_size=128, layout_noise=0.05)
    cases = []
    try:
        for scene in range(n_scenes):
            task = TASKS[list(TASKS)[scene % len(TASKS)]]
            obs, _ = env.reset(seed=seed * 100_000 + scene, options={"task": task.name})
            wording = grammar.paraphrases(task.name, 1, rng, held_out=True)[0]
            for view, image in obs["pixels"].items():
                truth = env.object_boxes(view)
                cases.append({"images": {view: image}, "instruction": wording, "state": obs["environment_state"],
                              "name": task.object_name,
                              "box": truth[task.object_name], "robot_box": truth[ROBOT_NAME]})  # fmt: skip
    finally:
        env.close()
    return cases


def randomised_cases(heldout: Path) -> list[dict]:
    cases = []
    for sample in load_tuning_samples(heldout, ("rewrite",)):
        grounded, obj = sample.grounded, sample.grounded.objects[0]
        cases.append({"images": {"view": sample.image}, "instruction": grounded.instruction, "state": None,
                      "name": obj.name,
                      "box": np.array(obj.box), "robot_box": np.array(grounded.robot_box),
                      "direction": obj.direction})  # fmt: skip
    return cases


def score(backend_config: MLLMConfig, cases: list[dict], latency_frames: int) -> dict:
    """Ask the backend on every case (through the same fallback path as rollouts) and score the answers."""
    from lerobot_oci.instruction import relative_direction

    backend = make_backend(backend_config)
    ious, directions, parsed, kept, latencies = [], [], 0, 0, []
    by_pair: dict[str, list[tuple[str, bool]]] = defaultdict(list)  # "object / view" -> (truth, right)
    for i, case in enumerate(cases):
        start = time.perf_counter()
        answer, error = ask_backend(backend, case["images"], case["instruction"], case["state"])
        if i < latency_frames:
            latencies.append(time.perf_counter() - start)
        kept += AugmentedInstruction.from_text(answer.to_text()).instruction == case["instruction"]
        if error is not None or not answer.objects:
            ious.append(0.0)
            continue
        parsed += 1
        obj = answer.objects[0]
        ious.append(box_iou(np.array(obj.box), case["box"]))
        truth = case.get("direction") or relative_direction(tuple(case["box"]), tuple(case["robot_box"]))
        directions.append(obj.direction == truth)
        by_pair[f"{case['name']} / {next(iter(case['images']))}"].append((truth, obj.direction == truth))
    backend.offload()
    return {
        "cases": len(cases),
        "mean_iou": float(np.mean(ious)),
        "direction_accuracy": float(np.mean(directions)) if directions else 0.0,
        "parse_rate": parsed / len(cases),
        "words_kept": kept / len(cases),
        "latency_ms_median": 1000 * statistics.median(latencies),
        "direction_by_pair": {
            pair: {"accuracy": sum(ok for _, ok in v) / len(v), "truths": dict(Counter(t for t, _ in v))}
            for pair, v in sorted(by_pair.items())
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="tiny-MLLM checkpoint folder (or Hub id)")
    parser.add_argument("--heldout", type=Path, default=None, help="a randomised held-out tuning set")
    parser.add_argument("--scenes", type=int, default=250, help="held-out env scenes (x2 views)")
    parser.add_argument("--seed", type=int, default=99)
    parser.add_argument("--latency-frames", type=int, default=20)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    conditions = {"env": env_cases(args.scenes, args.seed)}
    if args.heldout:
        conditions["randomised"] = randomised_cases(args.heldout)
    rows = []
    for condition, cases in conditions.items():
        backends = {"tiny": MLLMConfig(backend="tiny", model=args.model)}
        if condition == "env":
            backends["sim"] = MLLMConfig(backend="sim")
        for name, config in backends.items():
            rows.append({"backend": name, "condition": condition, **score(config, cases, args.latency_frames)})
    print("| backend | held-out condition | cases | mean IoU | direction acc. | parses | keeps words | latency |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['backend']} | {r['condition']} | {r['cases']} | {r['mean_iou']:.3f} | "
              f"{100 * r['direction_accuracy']:.1f} % | {100 * r['parse_rate']:.1f} % | "
              f"{100 * r['words_kept']:.1f} % | {r['latency_ms_median']:.1f} ms |")  # fmt: skip
    print(f"targets: mean IoU >= {TARGETS['mean_iou']}, direction >= 95 %, parses >= 99 %")
    for r in rows:
        for pair, found in r["direction_by_pair"].items():
            if r["backend"] == "tiny" and found["accuracy"] < 1:
                print(
                    f"{r['condition']}: {pair}: direction {100 * found['accuracy']:.1f} %, true directions "
                    f"{found['truths']}"
                )
    if args.json:
        record = {**provenance(), "args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}
        args.json.write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
