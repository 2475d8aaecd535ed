"""The `tiny` backend: the shipped `train-mllm` checkpoint (or a folder), asked through the same step as every
backend, and the full OCI path offline (annotation with embeddings, feature reuse in training, stock lerobot-eval)."""

from __future__ import annotations

import logging
import shutil
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import tiny_train_args
from lerobot.processor import create_transition

from lerobot_oci.annotations import AnnotationStore
from lerobot_oci.episodes import start_rollout
from lerobot_oci.instruction import ROBOT_NAME, box_iou
from lerobot_oci.mllm import MLLMConfig, make_backend
from lerobot_oci.mllm.tiny.backend import EMBEDDED_CHECKPOINT, resolve_checkpoint
from lerobot_oci.processor_oci import InstructionAugmentationStep

BIN = Path(sys.executable).parent
WIDTH = 192  # the shipped checkpoint's d_model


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
    assert backend.embedding_dim == WIDTH
    first = backend.augment({"left": image}, "could you pull open the microwave")
    assert first.instruction == "could you pull open the microwave" and first.embedding.shape == (4, WIDTH)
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
    assert out["observation"]["observation.mllm_embedding"].shape == (2, 8, WIDTH)
    assert step.calls == 2 and sum("OCI augment:" in r.getMessage() for r in caplog.records) == 2


def test_bad_references_are_clear_errors(tmp_path, kitchen_frame):
    backend = make_backend(MLLMConfig(backend="tiny", model=str(tmp_path / "nowhere")))
    with pytest.raises(FileNotFoundError, match="tiny-MLLM checkpoint"):
        backend.augment({"left": kitchen_frame[0]}, "open the microwave door")


@pytest.mark.slow
def test_oci_with_feature_reuse_trains_and_evaluates_offline_on_the_tiny_mllm(kitchen_demos, tmp_path, tiny_bert):
    """The whole OCI path with a learned MLLM and no download: annotate (instructions and embeddings), train with
    feature reuse, evaluate in stock lerobot-eval with the MLLM asked once per episode."""
    demos = tmp_path / "demos"
    shutil.copytree(kitchen_demos, demos)
    train = tmp_path / "train"
    args = tiny_train_args(demos, tiny_bert, train, steps=2, batch_size=4, repo_id="local/kitchen")
    args += ["--policy.augment_instruction=true", "--policy.mllm.backend=tiny", "--policy.use_feature_reuse=true",
             f"--policy.mllm_embedding_dim={WIDTH}"]  # fmt: skip
    trained = subprocess.run([str(BIN / "lerobot-train"), *args], capture_output=True, text=True)
    assert trained.returncode == 0, trained.stderr[-3000:]
    store = AnnotationStore.load(demos, MLLMConfig(backend="tiny"))
    assert len(store.records) == 4 and len(store.embeddings) == 4
    assert all(e.shape == (8, WIDTH) for e in store.embeddings.values())
    command = [str(BIN / "lerobot-eval"), f"--policy.path={train / 'checkpoints' / 'last' / 'pretrained_model'}",
               "--policy.device=cpu", "--env.type=kitchen", "--env.task=light_switch", "--env.image_size=32",
               "--env.episode_length=3", "--eval.n_episodes=2", "--eval.batch_size=2", "--eval.use_async_envs=false",
               f"--output_dir={tmp_path / 'eval'}"]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]
    assert sum("OCI augment:" in line for line in (result.stdout + result.stderr).splitlines()) == 2
