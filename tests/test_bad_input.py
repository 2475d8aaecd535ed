"""Bad flags and paths, as a user types them: each ends with one line that names the culprit and what to do,
a non-zero exit, and nothing created or deleted. The LeRobot CLIs run in this process (their own `main`
functions, with `sys.argv` as the shell would give it); one case also runs the real `lerobot-eval` binary."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import huggingface_hub
import pytest
from lerobot.scripts import lerobot_eval, lerobot_train

from lerobot_oci.cli import main as oci_main
from lerobot_oci.startup_errors import excepthook, restate

BIN = Path(sys.executable).parent
MISSING = "/no/such/dataset"


def _lerobot(script, argv: list[str], monkeypatch) -> int:
    monkeypatch.setattr(sys, "argv", ["lerobot", *argv])
    try:
        script()
    except SystemExit as exit_:
        return exit_.code if isinstance(exit_.code, int) else 1
    return 0


EVAL = ["--policy.path=/no/such/checkpoint", "--env.type=kitchen"]
TRAIN = ["--policy.type=oci", "--dataset.repo_id=local/x", f"--dataset.root={MISSING}", "--env.type=kitchen"]

# (command, argv, words the one line must hold)
CASES = {
    "eval: unknown task": (
        "eval",
        [*EVAL, "--env.task=open_fridge"],
        "`env.task`: unknown Kitchen task(s) ['open_fridge']",
    ),
    "eval: empty task": ("eval", [*EVAL, "--env.task="], "`env.task`: no Kitchen task"),
    "eval: unknown view": ("eval", [*EVAL, "--env.camera_views=top"], "`env.camera_views`: unknown camera view"),
    "eval: zero image size": ("eval", [*EVAL, "--env.image_size=0"], "`env.image_size`: is 0; give the square views"),
    "eval: negative layout noise": ("eval", [*EVAL, "--env.layout_noise=-0.1"], "`env.layout_noise`: is -0.1"),
    "eval: negative start noise": ("eval", [*EVAL, "--env.start_noise=-1"], "`env.start_noise`: is -1.0"),
    "eval: zero episode length": ("eval", [*EVAL, "--env.episode_length=0"], "`env.episode_length`: is 0"),
    # lerobot-train's env is optional, so draccus puts the reason on a line of its own, the last one
    "train: unknown task": ("train", [*TRAIN, "--env.task=kettle"], "`task`: unknown Kitchen task(s) ['kettle']"),
    "train: a backend for the plain baseline": (
        "train",
        [*TRAIN, "--policy.augment_instruction=false", "--policy.mllm.backend=tiny"],
        "`mllm.backend`: is 'tiny', but augment_instruction=false never asks it",
    ),
    "train: feature reuse on a backend without an embedding": (
        "train",
        [*TRAIN, "--policy.mllm.backend=sim", "--policy.use_feature_reuse=true"],
        "`use_feature_reuse`: is true, but backend 'sim' answers without an embedding",
    ),
    "train: augmentation through the none backend": (
        "train",
        [*TRAIN, "--policy.mllm.backend=none"],
        "`mllm.backend`: is 'none', which passes the plain instruction through",
    ),
    "annotate: no dataset there": (
        "oci",
        ["annotate", f"--dataset.root={MISSING}", "--mllm.backend=sim"],
        "no LeRobot dataset there",
    ),
    "show: no dataset there": (
        "oci",
        ["show", f"--dataset.root={MISSING}", "--mllm.backend=sim"],
        "no LeRobot dataset",
    ),
    "annotate: zero embedding tokens": (
        "oci",
        ["annotate", "--dataset.root=x", "--mllm.embedding_tokens=0"],
        "embedding_tokens must be at least 1",
    ),
    "annotate: unknown dtype": (
        "oci",
        ["annotate", "--dataset.root=x", "--mllm.dtype=float8"],
        "mllm.dtype is float32, bfloat16 or float16",
    ),
    "annotate: not a number": (
        "oci",
        ["annotate", "--dataset.root=x", "--mllm.embedding_tokens=many"],
        "embedding_tokens",
    ),
    "annotate: unknown flag": ("oci", ["annotate", "--dataset.root=x", "--mllm.colour=red"], "colour"),
    "annotate: backend none": ("oci", ["annotate", "--dataset.root=x", "--mllm.backend=none"], "nothing to annotate"),
    "finetune: no tuning data flag": ("oci", ["finetune-mllm", "--out=x"], "data"),
    "record: unknown task": (
        "oci",
        ["record-kitchen", "--root=x", "--tasks=fridge"],
        "record-kitchen: unknown Kitchen task(s) ['fridge']",
    ),
    "record: negative action noise": (
        "oci",
        ["record-kitchen", "--root=x", "--action-noise=-0.1"],
        "record-kitchen: action_noise is a standard deviation, so it cannot be negative",
    ),
    "record: slip rate above 1": (
        "oci",
        ["record-kitchen", "--root=x", "--slip-rate=2"],
        "record-kitchen: slip_rate is the share of episodes that slip, between 0 and 1",
    ),
    "record: no episodes": ("oci", ["record-kitchen", "--root=x", "--episodes-per-task=0"], "at least 1"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_bad_flag_is_one_line_naming_it_and_nothing_is_made(case, monkeypatch, capsys, tmp_path):
    command, argv, words = CASES[case]
    monkeypatch.chdir(tmp_path)  # relative paths such as `x` would land here
    if command == "oci":
        try:
            status = oci_main(argv)
        except SystemExit as exit_:
            status = exit_.code if isinstance(exit_.code, int) else 1
            if not isinstance(exit_.code, int):
                print(exit_.code, file=sys.stderr)
    else:
        status = _lerobot(lerobot_eval.eval_main if command == "eval" else lerobot_train.train, argv, monkeypatch)
    err = capsys.readouterr().err.strip().splitlines()
    assert status != 0
    assert err and words in err[-1], err[-5:]
    assert not any(tmp_path.iterdir()) and not Path(MISSING).exists(), "a bad flag made a folder"


# LeRobot's own start-up code fails on these before any OCI code runs; the plugin's hook adds the last line.
# (command, argv with {folder} for an existing folder without a checkpoint, words the last line must hold)
STARTUP_CASES = {
    "eval: no such checkpoint folder": (
        "eval",
        EVAL,
        "`--policy.path=/no/such/checkpoint`: no such folder on this machine, and not a Hub repo id; give",
    ),
    "eval: a folder without config.json": (
        "eval",
        ["--policy.path={folder}", "--env.type=kitchen"],
        "`--policy.path={folder}`: the folder has no config.json; give a checkpoint's folder",
    ),
    "eval: a repo id the offline cache does not hold": (
        "eval",
        ["--policy.path=oci-tests/never-downloaded", "--env.type=kitchen"],
        "`--policy.path=oci-tests/never-downloaded`: not a folder here, and not in this machine's Hugging Face cache",
    ),
    "train: no such dataset folder": (
        "train",
        [*TRAIN, "--policy.push_to_hub=false"],
        f"`--dataset.root={MISSING}`: no LeRobot dataset there (no meta/info.json)",
    ),
}


@pytest.mark.parametrize("case", list(STARTUP_CASES))
def test_a_missing_checkpoint_or_dataset_ends_with_one_line_naming_the_flag(case, monkeypatch, capsys, tmp_path):
    command, argv, words = STARTUP_CASES[case]
    argv, words = [arg.replace("{folder}", str(tmp_path)) for arg in argv], words.replace("{folder}", str(tmp_path))
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)  # no network lookups from a test
    monkeypatch.setattr(sys, "argv", ["lerobot", *argv])
    with pytest.raises(Exception) as raised:
        (lerobot_eval.eval_main if command == "eval" else lerobot_train.train)()
    excepthook(raised.type, raised.value, raised.tb)  # what Python calls for the uncaught error
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("lerobot-oci: ") and words in err[-1], err[-3:]
    assert "Traceback (most recent call last):" in err, "the original traceback is kept above the line"
    assert not any(tmp_path.iterdir()) and not Path(MISSING).exists(), "a bad flag made a folder"


def test_a_checkpoint_the_online_hub_does_not_have_is_named_with_its_flag():
    # Online, LeRobot turns the Hub's 404 into this FileNotFoundError (lerobot/configs/policies.py).
    error = FileNotFoundError("config.json not found on the HuggingFace Hub in org/typo")
    line = restate(error, ["lerobot-eval", "--policy.path=org/typo", "--env.type=kitchen"])
    assert line.startswith("`--policy.path=org/typo`: not a folder here, and the Hub has no such checkpoint")
    assert restate(ValueError("anything else"), ["lerobot-eval"]) is None


def test_the_real_lerobot_eval_binary_ends_a_missing_checkpoint_with_the_plugins_line():
    result = subprocess.run([str(BIN / "lerobot-eval"), *EVAL], capture_output=True, text=True)
    assert result.returncode == 1
    assert result.stderr.strip().splitlines()[-1].startswith("lerobot-oci: `--policy.path=/no/such/checkpoint`: ")


def test_the_real_lerobot_eval_binary_says_a_bad_env_flag_in_one_line():
    command = [str(BIN / "lerobot-eval"), *EVAL, "--env.task=open_fridge"]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 1
    assert result.stderr.strip().splitlines()[-1].startswith("error: `env.task`: unknown Kitchen task(s)")
    assert "Traceback" not in result.stderr
