"""LeRobot's own entry points drive OCI: plugin discovery and `lerobot-train` to a reloadable checkpoint."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import make_lerobot_dataset, tiny_train_args
from lerobot.configs import PreTrainedConfig
from lerobot.datasets import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from safetensors.torch import load_file

BIN = Path(sys.executable).parent


def test_plugin_resolves_after_register_third_party_plugins_only():
    """A fresh interpreter that never imports lerobot_oci itself finds the policy and its processors."""
    script = """
from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()
import sys
assert 'lerobot_oci' in sys.modules
from lerobot.policies.factory import get_policy_class, make_policy_config, make_pre_post_processors
from lerobot.configs import FeatureType, PolicyFeature
cls = get_policy_class('oci')
cfg = make_policy_config('oci', device='cpu', image_encoder_weights=None,
    input_features={'observation.images.front': PolicyFeature(FeatureType.VISUAL, (3, 32, 32))},
    output_features={'action': PolicyFeature(FeatureType.ACTION, (2,))})
pre, post = make_pre_post_processors(cfg)
print(cls.__name__, [type(s).__name__ for s in pre.steps], [type(s).__name__ for s in post.steps])
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout
    assert "OCIPolicy" in out
    for step in (
        "RenameObservationsProcessorStep",
        "InstructionAugmentationStep",
        "OCITokenizerStep",
        "DeviceProcessorStep",
        "NormalizerProcessorStep",
        "UnnormalizerProcessorStep",
    ):
        assert step in out


def test_lerobot_train_then_reload_gives_the_same_actions(tmp_path, tiny_t5):
    root = tmp_path / "dataset"
    make_lerobot_dataset(root, n_episodes=3, n_frames=6)
    output = tmp_path / "train"
    command = [
        str(BIN / "lerobot-train"),
        *tiny_train_args(root, tiny_t5, output, steps=6, batch_size=4),
        "--policy.chunk_size=2",
        "--policy.n_action_steps=2",
        "--log_freq=2",
    ]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    checkpoint = output / "checkpoints" / "last" / "pretrained_model"
    saved = json.loads((checkpoint / "config.json").read_text())
    assert saved["type"] == "oci" and saved["chunk_size"] == 2 and saved["use_feature_reuse"] is False

    # LeRobot's own loading path, as lerobot-eval takes it.
    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.pretrained_path = checkpoint
    dataset = LeRobotDataset("local/oci_tiny", root=root)
    policy = make_policy(config, ds_meta=dataset.meta)
    preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path=str(checkpoint))
    frames = torch.utils.data.default_collate([dataset[i] for i in (0, 7, 13)])
    frames.pop("action")
    policy.reset()
    normalised = policy.select_action(preprocessor(dict(frames)))
    before = postprocessor(normalised.clone())
    assert torch.isfinite(before).all()
    # The postprocessor maps this same step's normalised action through the checkpoint's saved action stats
    # (MEAN_STD: action = normalised * std + mean), read from the postprocessor's own state file.
    assert config.normalization_mapping["ACTION"].value == "MEAN_STD"
    (stats_file,) = checkpoint.glob("policy_postprocessor_step_*_unnormalizer_processor.safetensors")
    stats = load_file(stats_file)
    mean, std = stats["action.mean"], stats["action.std"]
    assert mean.shape == std.shape == (9,) and not torch.allclose(std, torch.ones(9)), "stats are not identity"
    torch.testing.assert_close(before, normalised * std + mean)

    resaved = tmp_path / "resaved"
    policy.save_pretrained(resaved)
    preprocessor.save_pretrained(resaved)
    postprocessor.save_pretrained(resaved)
    again = type(policy).from_pretrained(resaved)
    pre2, post2 = make_pre_post_processors(again.config, pretrained_path=str(resaved))
    again.reset()
    torch.testing.assert_close(post2(again.select_action(pre2(dict(frames)))), before, rtol=0, atol=0)


@pytest.mark.slow
def test_accelerate_launch_trains_on_two_processes(tmp_path, tiny_t5):
    root = tmp_path / "dataset"
    make_lerobot_dataset(root, n_episodes=2, n_frames=6)
    command = [
        str(BIN / "accelerate"),
        "launch",
        "--multi_gpu",  # with no CUDA this starts two CPU processes (torchrun); `--cpu` would start one
        "--num_processes=2",
        "--num_machines=1",
        "--mixed_precision=no",
        "--dynamo_backend=no",
        str(BIN / "lerobot-train"),
        *tiny_train_args(root, tiny_t5, tmp_path / "train", steps=3, batch_size=2),
    ]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert (tmp_path / "train" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").exists()
