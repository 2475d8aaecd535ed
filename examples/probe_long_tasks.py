"""Whether a remedy makes the long Kitchen tasks learnable: one policy trained on a few tasks only, by the
benchmark's own runner (stock `lerobot-train` and `lerobot-eval`, the steps rule, the evaluation seeds from
`EVAL_SEED` checked against the recording), with the remedy as a setting:

    # the control: plain, single-step, the bottom burner and the microwave, 25 clean demonstrations each, fixed
    .venv/bin/python examples/probe_long_tasks.py --out outputs/probe_long_tasks/clean
    # DART-style demonstrations: the arm executed the expert's action plus N(0, 0.05) while recording
    .venv/bin/python examples/probe_long_tasks.py --out outputs/probe_long_tasks/dart005 --action-noise 0.05
    # demonstrations that show a lost handle grasped again: every recorded episode pushed once while holding it
    .venv/bin/python examples/probe_long_tasks.py --out outputs/probe_long_tasks/slips5 --slip-rate 1 \\
        --tasks slide_cabinet,hinge_cabinet,light_switch,bottom_burner,microwave --train-flag=...
    # 10-step action chunks with ACT's temporal ensembling
    .venv/bin/python examples/probe_long_tasks.py --out outputs/probe_long_tasks/chunks \\
        --train-flag=--policy.chunk_size=10 --train-flag=--policy.n_action_steps=1 \\
        --train-flag=--policy.temporal_ensemble_coeff=0.01
    # the learning rate decayed to 1 % over the run (cosine) instead of the preset's constant 1e-4
    .venv/bin/python examples/probe_long_tasks.py --out outputs/probe_long_tasks/cosine \\
        --train-flag=--use_policy_training_preset=false --train-flag=--optimizer.type=adamw_fused \\
        --train-flag=--optimizer.lr=1e-4 --train-flag=--optimizer.weight_decay=1e-4 \\
        --train-flag=--scheduler.type=cosine_decay_with_warmup --train-flag=--scheduler.num_warmup_steps=0 \\
        --train-flag=--scheduler.num_decay_steps=1000000000 --train-flag=--scheduler.peak_lr=1e-4 \\
        --train-flag=--scheduler.decay_lr=1e-6
    # any remedy on all five tasks: the standard grid's plain fixed/25 cell with that one change
    .venv/bin/python examples/probe_long_tasks.py --out outputs/probe_long_tasks/chunks5 \\
        --tasks slide_cabinet,hinge_cabinet,light_switch,bottom_burner,microwave --train-flag=...
    # OCI in the far layout (objects spread twice as far as in the standard grid's moved one), the standard recipe
    .venv/bin/python examples/probe_long_tasks.py --out outputs/probe_long_tasks/oci_far5 --variant oci --layout far \\
        --tasks slide_cabinet,hinge_cabinet,light_switch,bottom_burner,microwave \\
        --train-flag=--policy.chunk_size=10 --train-flag=--policy.n_action_steps=1 \\
        --train-flag=--policy.temporal_ensemble_coeff=0.01

`--train-flag`s replace the standard budget's own (its action chunks), so a probe without one trains the
paper's single-step head: the control the remedies were measured against.

Each folder is one probe (a rerun resumes it, other settings are refused, another `--seed` adds a cell); the
per-task success rates are printed and kept in OUT/results.json with the commands that produced them. On two
cores, two cells at once on one thread each, loading their own batches, finish sooner than the same cells one
after the other (the notes, "Two cells at once on two cores"):

    .venv/bin/python examples/probe_long_tasks.py --out ... --seed 0 1 --workers 2 --data-workers 0 ...
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from lerobot_oci.benchmark import BUDGETS, benchmark
from lerobot_oci.benchmark.budgets import LAYOUT_NOISE, Budget
from lerobot_oci.benchmark.variants import VARIANTS


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--tasks", default="bottom_burner,microwave")
    parser.add_argument("--variant", default="plain", choices=sorted(VARIANTS))
    parser.add_argument("--backend", default="tiny", help="the MLLM backend of an OCI variant")
    parser.add_argument("--layout", default="fixed", choices=sorted(LAYOUT_NOISE))
    parser.add_argument("--demos", type=int, default=25)
    parser.add_argument("--seed", type=int, nargs="+", default=[0], help="the training seed(s), one cell each")
    parser.add_argument(
        "--workers", type=int, default=1, help="cells trained and evaluated at once, each on cpu_count / N threads"
    )
    parser.add_argument(
        "--data-workers",
        type=int,
        default=BUDGETS["standard"].num_workers,
        help="lerobot-train's --num_workers (0: each cell loads its batches in its own process)",
    )
    parser.add_argument("--action-noise", type=float, default=0.0, help="DART-style recording (0: clean)")
    parser.add_argument("--slip-rate", type=float, default=0.0, help="share of recorded episodes pushed to slip")
    parser.add_argument("--train-flag", action="append", default=[], help="an extra lerobot-train flag")
    parser.add_argument("--epochs", type=float, default=BUDGETS["standard"].epochs)
    parser.add_argument("--eval-episodes", type=int, default=BUDGETS["standard"].eval_episodes)
    return parser.parse_args(argv)


def probe_budget(args: argparse.Namespace) -> Budget:
    """The standard budget's training and evaluation settings, narrowed to one cell of the probed tasks."""
    return replace(
        BUDGETS["standard"],
        name="long_tasks",
        tasks=tuple(args.tasks.split(",")),
        layouts=(args.layout,),
        demos=(args.demos,),
        seeds=tuple(args.seed),
        variants=(args.variant,),
        backends=(args.backend,),
        only=(),
        epochs=args.epochs,
        eval_episodes=args.eval_episodes,
        action_noise=args.action_noise,
        slip_rate=args.slip_rate,
        train_flags=tuple(args.train_flag),
        num_workers=args.data_workers,
    )


def main() -> None:
    args = parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s", force=True)
    result = benchmark(probe_budget(args), args.out, measure=False, workers=args.workers)
    for cell in result["cells"]:
        rates = {task: f"{100 * t['success_rate']:.0f} %" for task, t in cell["per_task"].items()}
        print(json.dumps({"cell": cell["key"], "success": f"{100 * cell['success_rate']:.1f} %", **rates}))


if __name__ == "__main__":
    main()
