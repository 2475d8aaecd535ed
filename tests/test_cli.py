"""`lerobot-oci` is installed as a console script and offers the project's commands."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_oci.cli import main

BIN = Path(sys.executable).parent


def test_console_script_lists_the_commands():
    out = subprocess.run([str(BIN / "lerobot-oci"), "--help"], capture_output=True, text=True, check=True).stdout
    assert "record-kitchen" in out and "convert-real-franka" in out


def test_unknown_command_is_refused():
    with pytest.raises(SystemExit) as error:
        main(["train-everything"])
    assert error.value.code == 2


def test_convert_command_reports_a_missing_folder(tmp_path, capsys):
    assert main(["convert-real-franka", "--raw", str(tmp_path / "nowhere"), "--root", str(tmp_path / "out")]) == 1
    assert "nowhere" in capsys.readouterr().err
