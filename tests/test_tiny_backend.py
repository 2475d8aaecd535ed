"""The `tiny` backend: the shipped `train-mllm` checkpoint (or a folder), asked through the same step as every
backend, and the full OCI path offline (annotation with embeddings, feature reuse in training, stock lerobot-eval)."""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TINY_MLLM_WIDTH, tiny_train_args
from faulty_backend import FAULTS
from lerobot.processor import create_transition

from lerobot_oci.annotations import AnnotationStore
from lerobot_oci.episodes import start_rollout
from lerobot_oci.instruction import ROBOT_NAME, box_iou
from lerobot_oci.mllm import MLLMConfig, make_backend
from lerobot_oci.mllm.base import MLLMConfigurationError
from lerobot_oci.mllm.tiny.backend import EMBEDDED_CHECKPOINT, resolve_checkpoint
from lerobot_oci.processor_oci import InstructionAugmentationStep

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def kitchen_frame():
    """A first frame as `lerobot-eval --env.type=kitchen --env.layout_noise=0.05` renders it, with its truth."""
    from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv

    env = FrankaKitchenEnv(task="microwave", camera_views="left", image_size=128, layout_noise=0.05)
    try:
        obs, _ = env.reset(seed=12345)
        return obs["pixels"]["left"], env.object_boxes("left")
    finally:
        env.close()


def test_the_shipped_checkpoint_grounds_the_microwave_and_reloads_after_offload(kitchen_frame):
    image, truth = kitchen_frame
    backend = make_backend(MLLMConfig(backend="tiny", embedding_tokens=4))
    assert backend.embedding_dim == TINY_MLLM_WIDTH
    first = backend.augment({"left": image}, "could you pull open the microwave")
    assert first.instruction == "could you pull open the microwave" and first.embedding.shape == (4, TINY_MLLM_WIDTH)
    assert [o.name for o in first.objects] == ["microwave"], "the referred object, no distractor"
    assert box_iou(np.array(first.objects[0].box), truth["microwave"]) > 0.6
    assert box_iou(np.array(first.robot_box), truth[ROBOT_NAME]) > 0.6
    backend.offload()
    assert backend.model is None
    again = backend.augment({"left": image}, "could you pull open the microwave")
    assert again.objects == first.objects and np.allclose(again.embedding, first.embedding)


def test_a_local_checkpoint_folder_loads_like_the_shipped_one(tmp_path, kitchen_frame):
    image, _ = kitchen_frame
    shutil.copytree(resolve_checkpoint(EMBEDDED_CHECKPOINT), tmp_path / "copy")
    local = make_backend(MLLMConfig(backend="tiny", model=str(tmp_path / "copy")))
    shipped = make_backend(MLLMConfig(backend="tiny"))
    assert (
        local.augment({"v": image}, "turn the knob").to_text()
        == shipped.augment({"v": image}, "turn the knob").to_text()
    )


def test_the_step_adds_the_embedding_and_logs_each_call(caplog):
    step = InstructionAugmentationStep(mllm=asdict(MLLMConfig(backend="tiny")))
    images = torch.rand(2, 3, 48, 48)
    tasks = ["open the microwave door", "turn on the light switch"]
    transition = create_transition(observation={"observation.images.left": images}, complementary_data={"task": tasks})
    start_rollout()
    with caplog.at_level(logging.INFO, logger="lerobot_oci.processor_oci"):
        out = step(transition)
    assert out["observation"]["observation.mllm_embedding"].shape == (2, 8, TINY_MLLM_WIDTH)
    assert step.calls == 2 and sum("OCI augment:" in r.getMessage() for r in caplog.records) == 2


def test_bad_references_stop_at_start_up_with_one_line(tmp_path):
    with pytest.raises(MLLMConfigurationError, match="no folder of 'tiny' weights"):
        make_backend(MLLMConfig(backend="tiny", model=str(tmp_path / "nowhere")))
    (tmp_path / "empty").mkdir()
    backend = make_backend(MLLMConfig(backend="tiny", model=str(tmp_path / "empty")))
    with pytest.raises(MLLMConfigurationError, match="cannot load the tiny MLLM"):
        backend.augment({"left": np.zeros((128, 128, 3), np.uint8)}, "open the microwave door")


@pytest.fixture(scope="module")
def tiny_oci_checkpoint(kitchen_demos, tmp_path_factory, tiny_bert) -> Path:
    """`--policy.type=oci` with no method flag, trained by stock lerobot-train (2 steps) on a copy of the demos: the
    method, i.e. the embedded tiny MLLM rewrites (and annotates first, instructions and embeddings) and feature
    reuse reads its embedding at the width the backend has."""
    work = tmp_path_factory.mktemp("tiny_oci")
    demos = work / "demos"
    shutil.copytree(kitchen_demos, demos)
    train = work / "train"
    args = tiny_train_args(demos, tiny_bert, train, steps=2, batch_size=4, repo_id="local/kitchen", method=())
    trained = subprocess.run([str(BIN / "lerobot-train"), *args], capture_output=True, text=True)
    assert trained.returncode == 0, trained.stderr[-3000:]
    store = AnnotationStore.load(demos, MLLMConfig(backend="tiny"))
    assert len(store.records) == 4 and len(store.embeddings) == 4
    assert all(e.shape == (8, TINY_MLLM_WIDTH) for e in store.embeddings.values())
    checkpoint = train / "checkpoints" / "last" / "pretrained_model"
    saved = json.loads((checkpoint / "config.json").read_text())
    assert saved["augment_instruction"] is True and saved["mllm"]["backend"] == "tiny"
    assert saved["use_feature_reuse"] is True and saved["mllm_embedding_dim"] == TINY_MLLM_WIDTH
    return checkpoint


def _eval_command(checkpoint: Path | str, output: Path, episodes: int, *flags: str) -> list[str]:
    return [f"--policy.path={checkpoint}", "--policy.device=cpu", "--env.type=kitchen", "--env.task=light_switch",
            "--env.image_size=32", "--env.episode_length=2", f"--eval.n_episodes={episodes}", "--eval.batch_size=2",
            "--eval.use_async_envs=false", f"--output_dir={output}", *flags]  # fmt: skip


def _log_lines(result: subprocess.CompletedProcess, prefix: str) -> list[str]:
    return [line for line in (result.stdout + result.stderr).splitlines() if prefix in line]


@pytest.mark.slow
def test_oci_pulled_by_repo_id_evaluates_offline_on_the_tiny_mllm(tiny_oci_checkpoint, tmp_path):
    """`lerobot-eval --policy.path=<org>/<name>`: LeRobot's own Hub code finds the checkpoint and its processors in
    a Hugging Face cache (as `push_to_hub` then a download on another machine leave it), offline; the tiny
    backend's weights resolve from the package as they would anywhere; the MLLM is asked once per episode and
    the log says which backend and weights ran."""
    repo_id, revision = "oci-tests/tiny-kitchen", "0123456789abcdef0123456789abcdef01234567"
    cached = tmp_path / "hf_home" / "hub" / f"models--{repo_id.replace('/', '--')}"
    shutil.copytree(tiny_oci_checkpoint, cached / "snapshots" / revision)
    (cached / "refs").mkdir()
    (cached / "refs" / "main").write_text(revision)
    env = {key: value for key, value in os.environ.items() if not key.startswith("HF_")}
    env |= {"HF_HOME": str(tmp_path / "hf_home"), "HF_HUB_OFFLINE": "1"}
    command = [str(BIN / "lerobot-eval"), *_eval_command(repo_id, tmp_path / "eval", 2)]
    result = subprocess.run(command, capture_output=True, text=True, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    assert (tmp_path / "eval" / "eval_info.json").is_file()
    assert len(_log_lines(result, "OCI augment:")) == 2
    backend_lines = _log_lines(result, "OCI MLLM: backend 'tiny'")
    assert backend_lines and "digest" in backend_lines[0], "the log names the weights that ran"


@pytest.mark.slow
def test_every_backend_fault_in_stock_lerobot_eval_is_a_counted_fallback(tiny_oci_checkpoint, tmp_path):
    """A backend failing each way of `FAULTS` in turn (chosen by a --policy.mllm override of the checkpoint's):
    the eval finishes and writes its results, each fault is one fallback of its own episode, and no
    non-finite embedding reaches the policy nor any non-finite action the simulator."""
    report = tmp_path / "faults.json"
    episodes = len(FAULTS) + 1
    command = [
        sys.executable,
        str(Path(__file__).with_name("faulty_backend.py")),
        *_eval_command(tiny_oci_checkpoint, tmp_path / "eval", episodes, "--policy.mllm.backend=faulty"),
    ]
    result = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "FAULT_REPORT": str(report)})
    assert result.returncode == 0, result.stderr[-3000:]
    assert json.loads((tmp_path / "eval" / "eval_info.json").read_text())["overall"]["n_episodes"] == episodes
    assert _log_lines(result, "OCI MLLM: the --policy.mllm flags replace"), "the override is said, not silent"
    assert len(_log_lines(result, "OCI augment:")) == episodes
    fallbacks = _log_lines(result, "OCI augment fallback:")
    assert len(fallbacks) == len(FAULTS) and f"({len(FAULTS)} of {len(FAULTS)} episodes" in fallbacks[-1]
    seen = json.loads(report.read_text())
    assert seen["actions"] > 0 and seen["non_finite_actions"] == 0 and seen["non_finite_embeddings"] == 0


@pytest.mark.slow
@pytest.mark.parametrize(
    ("flag", "words"),
    [
        ("--policy.mllm.backend=bogus", "unknown MLLM backend 'bogus'"),
        ("--policy.mllm.model=/no/such/folder", "no folder of 'tiny' weights"),
    ],
)
def test_a_bad_mllm_override_stops_lerobot_eval_before_any_episode(tiny_oci_checkpoint, tmp_path, flag, words):
    command = [str(BIN / "lerobot-eval"), *_eval_command(tiny_oci_checkpoint, tmp_path / "eval", 2, flag)]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode != 0 and words in result.stderr.strip().splitlines()[-1]
    assert not _log_lines(result, "OCI augment:"), "no episode ran"
