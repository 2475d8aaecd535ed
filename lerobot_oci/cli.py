"""`lerobot-oci`: the project's own commands (everything else is LeRobot's `lerobot-train` / `lerobot-eval`)."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable
from types import ModuleType


def _commands() -> dict[str, tuple[str, ModuleType]]:
    from lerobot_oci import annotations, show
    from lerobot_oci.benchmark import command as benchmark
    from lerobot_oci.data import real_franka, record_kitchen
    from lerobot_oci.mllm import finetune, tuning_data
    from lerobot_oci.mllm.tiny import command as train_mllm

    return {
        "annotate": ("run the MLLM once per episode of a dataset and store its answers", annotations),
        "record-kitchen": ("record scripted-expert Kitchen demonstrations as a LeRobot dataset", record_kitchen),
        "convert-real-franka": ("convert raw real-Franka recordings into a LeRobot dataset", real_franka),
        "show": ("draw an episode's first frame with its grounded boxes and augmented instruction", show),
        "make-tuning-data": ("render Kitchen scenes into the MLLM's referring and rewrite tuning sets", tuning_data),
        "finetune-mllm": ("fine-tune a transformers MLLM backend on the tuning sets (projector or LoRA)", finetune),
        "train-mllm": ("train the embedded tiny MLLM from scratch on Kitchen scenes (data, stages, card)", train_mllm),
        "benchmark": ("the paper's Kitchen experiments: train and evaluate every cell, then the report", benchmark),
    }


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, Callable[[argparse.Namespace], int]]]:
    parser = argparse.ArgumentParser(prog="lerobot-oci", description=__doc__)
    subparsers = parser.add_subparsers(dest="command", required=True)
    runners = {}
    for name, (help_text, module) in _commands().items():
        if getattr(module, "TAKES_DRACCUS_FLAGS", False):
            subparsers.add_parser(name, help=help_text, add_help=False).set_defaults(draccus_flags=True)
        else:
            module.add_arguments(subparsers.add_parser(name, help=help_text, description=module.__doc__))
        runners[name] = module.run
    return parser, runners


def main(argv: list[str] | None = None) -> int:
    # force: an import (LeRobot's) may have set up the root logger already, which would drop our INFO lines
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s", force=True)
    parser, runners = build_parser()
    args, flags = parser.parse_known_args(argv)
    if getattr(args, "draccus_flags", False):
        args.flags = flags
    elif flags:
        parser.error(f"unrecognized arguments: {' '.join(flags)}")
    return runners[args.command](args)
