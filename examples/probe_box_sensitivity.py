"""Box sensitivity of trained OCI checkpoints over all frames, over the approach and over the first frame.

The benchmark records each OCI cell's box sensitivity over 64 frames of its training data
(`lerobot_oci/benchmark/sensitivity.py`). Most of those frames come after the grasp, where the state says what
to do and the position adds nothing to the loss (`probe_position_information.py`), so this also measures it on
the approach (each episode's first 10 frames) and on the first frame alone, where a policy that reads the boxes
should react most, at the shifts given (0.03 is 4 px of a 128 px frame). With 25 episodes per task a dataset
has 125 first frames, so that pool's 64 are about half of them.

    .venv/bin/python examples/probe_box_sensitivity.py \\
        outputs/benchmark_standard/runs/oci-tiny-moved-left-25demos-seed0/train/checkpoints/last/pretrained_model \\
        [more checkpoints] [--shifts 0.03 0.1] [--json examples/results/box_sensitivity.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import lerobot_policy_oci  # noqa: F401  (registers the oci policy type with LeRobot)
from lerobot_oci.benchmark.provenance import provenance
from lerobot_oci.benchmark.sensitivity import (
    APPROACH_STEPS,
    carries_boxes,
    load_trained_policy,
    measure_box_sensitivity,
)

FRAME_POOLS = {"all": None, "approach": APPROACH_STEPS, "first_step": 1}  # name -> each episode's first steps


def checkpoint_parser(description: str, frames: int) -> argparse.ArgumentParser:
    """The arguments every checkpoint probe takes: the checkpoints, how many frames, and a JSON to write."""
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoints", type=Path, nargs="+", help="pretrained_model folders of OCI cells")
    parser.add_argument("--frames", type=int, default=frames)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    return parser


def check_checkpoints(checkpoints: list[Path]) -> None:
    missing = [str(c) for c in checkpoints if not (c / "config.json").is_file()]
    if missing:
        raise SystemExit(f"no config.json in {', '.join(missing)}: give .../checkpoints/last/pretrained_model folders")


def main() -> None:
    parser = checkpoint_parser(__doc__, frames=64)
    parser.add_argument("--shifts", type=float, nargs="+", default=[0.03])
    args = parser.parse_args()
    check_checkpoints(args.checkpoints)
    rows = []
    print("| checkpoint | shift | all frames | approach | first step |")
    print("|---|---|---|---|---|")
    for checkpoint in args.checkpoints:
        if not carries_boxes(checkpoint):
            raise SystemExit(f"{checkpoint}: its instructions carry no boxes; give an OCI checkpoint")
        trained = load_trained_policy(checkpoint)  # once per checkpoint, for every shift and frame pool
        for shift in args.shifts:
            figures = {
                name: measure_box_sensitivity(trained, args.frames, shift, first_steps=steps)
                for name, steps in FRAME_POOLS.items()
            }
            rows.append({"checkpoint": str(checkpoint), "shift": shift, **figures})
            shown = " | ".join(f"{f['box_sensitivity']:.3f}" for f in figures.values())
            print(f"| {checkpoint} | {shift} | {shown} |")
    if args.json:
        args.json.write_text(json.dumps({**provenance(), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
