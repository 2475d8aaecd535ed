"""The train-config presets in policies/: `lerobot-train --config_path=policies/<name>.json` reads them, and
each one trains its row exactly as a 25-demo cell of the standard benchmark does."""

from __future__ import annotations

from pathlib import Path

import draccus
import pytest
from lerobot.configs.train import TrainPipelineConfig

from lerobot_oci import OCIConfig
from lerobot_oci.benchmark import BUDGETS
from lerobot_oci.benchmark.cells import Cell, train_command

PRESETS = Path(__file__).resolve().parents[1] / "policies"
SAME_AS_THE_BENCHMARK = (
    "augment_instruction",
    "use_feature_reuse",
    "mllm_embedding_dim",
    "use_absolute_position",
    "use_relative_position",
    "use_amp",
    "cache_image_features",
    "chunk_size",
    "n_action_steps",
    "temporal_ensemble_coeff",
)


def _preset(name: str) -> TrainPipelineConfig:
    """What lerobot-train does with --config_path (and a --dataset.root override)."""
    return TrainPipelineConfig.from_pretrained(PRESETS / f"{name}.json", cli_args=["--dataset.root=/data/kitchen"])


def _benchmark_cell(variant: str, backend: str | None) -> TrainPipelineConfig:
    budget = BUDGETS["standard"]
    cell = Cell(variant, backend, "fixed", "left", 25, 0)
    steps = budget.training_steps(5239)  # the 25-demo dataset's frames
    command = train_command(cell, budget, Path("/data/kitchen"), Path("/out"), "cpu", steps, 500)
    return draccus.parse(TrainPipelineConfig, args=command[1:])


@pytest.mark.parametrize(
    ("preset", "variant", "backend"), [("oci_kitchen", "oci", "tiny"), ("plain_kitchen", "plain", None)]
)
def test_a_preset_trains_its_row_as_the_standard_benchmark_does(preset, variant, backend):
    loaded, cell = _preset(preset), _benchmark_cell(variant, backend)
    assert isinstance(loaded.policy, OCIConfig) and str(loaded.dataset.root) == "/data/kitchen"
    for name in SAME_AS_THE_BENCHMARK:
        assert getattr(loaded.policy, name) == getattr(cell.policy, name), name
    assert loaded.policy.mllm.backend == cell.policy.mllm.backend
    assert (loaded.steps, loaded.batch_size, loaded.seed) == (cell.steps, cell.batch_size, cell.seed) == (4912, 64, 0)


def test_the_oci_preset_is_the_method_and_the_plain_one_its_baseline():
    oci, plain = _preset("oci_kitchen").policy, _preset("plain_kitchen").policy
    assert oci.augment_instruction and oci.use_feature_reuse and oci.mllm.backend == "tiny"
    assert oci.mllm_embedding_dim == 192, "the tiny MLLM's width"
    assert not plain.augment_instruction and not plain.use_feature_reuse and plain.mllm.backend == "none"
