"""`lerobot-oci`: the project's own commands (everything else is LeRobot's `lerobot-train` / `lerobot-eval`)."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable
from types import ModuleType


def _commands() -> dict[str, tuple[str, ModuleType]]:
    from lerobot_oci.data import real_franka, record_kitchen

    return {
        "record-kitchen": ("record scripted-expert Kitchen demonstrations as a LeRobot dataset", record_kitchen),
        "convert-real-franka": ("convert raw real-Franka recordings into a LeRobot dataset", real_franka),
    }


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, Callable[[argparse.Namespace], int]]]:
    parser = argparse.ArgumentParser(prog="lerobot-oci", description=__doc__)
    subparsers = parser.add_subparsers(dest="command", required=True)
    runners = {}
    for name, (help_text, module) in _commands().items():
        module.add_arguments(subparsers.add_parser(name, help=help_text, description=module.__doc__))
        runners[name] = module.run
    return parser, runners


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    parser, runners = build_parser()
    args = parser.parse_args(argv)
    return runners[args.command](args)
