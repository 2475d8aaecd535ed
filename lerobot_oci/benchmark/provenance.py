"""Where a result came from: the commit and whether the tree was dirty, the versions, the machine and the
exact command, written into every benchmark record and every JSON result under `examples/results/`."""

from __future__ import annotations

import os
import platform
import shlex
import subprocess
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path


def provenance() -> dict:
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, check=True)
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=here, capture_output=True, text=True
        )
        git = {"commit": commit.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.CalledProcessError):
        git = {"commit": None, "dirty": None}
    packages = ("lerobot", "lerobot_policy_oci", "torch", "transformers", "mujoco", "gymnasium_robotics")
    return {
        **git,
        "versions": {name: _version(name) for name in packages} | {"python": platform.python_version()},
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count()},
        "command": command_line(sys.argv),
    }


def command_line(argv: list[str]) -> str:
    """The command as a person would type it again: an installed CLI by its name (`lerobot-oci benchmark ...`,
    not the venv's full path), a script as `python <path>`, and `python -c` said as such."""
    program, *args = argv
    if program == "-c":
        return shlex.join(["python", "-c", *args])
    if program.endswith(".py"):
        return shlex.join(["python", program, *args])
    return shlex.join([Path(program).name, *args])


def _version(name: str) -> str | None:
    try:
        return version(name)
    except PackageNotFoundError:
        return None
