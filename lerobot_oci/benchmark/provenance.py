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
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), **cpu_description(_cpuinfo())},
        "command": command_line(sys.argv),
    }


SPEED_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
"""The instruction sets that decide what a step costs: without avx512_bf16 or AMX, bf16 autocast is emulated and
runs slower than fp32, so two hosts' timings compare only with these beside them."""


def cpu_description(cpuinfo: str) -> dict:
    """The CPU's model and its SPEED_FLAGS from /proc/cpuinfo's text (`platform.processor()` is empty on Linux);
    the platform's own answer where there is no such file."""
    fields = dict(line.split(":", 1) for line in cpuinfo.splitlines() if ":" in line)
    fields = {key.strip(): value.strip() for key, value in fields.items()}
    flags = set(fields.get("flags", "").split())
    return {
        "processor": fields.get("model name") or platform.processor(),
        "cpu_flags": [flag for flag in SPEED_FLAGS if flag in flags],
    }


def _cpuinfo() -> str:
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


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
