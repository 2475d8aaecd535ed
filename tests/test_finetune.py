"""`lerobot-oci finetune-mllm` on the Kitchen tuning sets: projector-only tuning changes the alignment layers
and nothing else; LoRA is merged so the saved folder loads through the backend's ordinary path."""

from __future__ import annotations

import json
import math

import pytest
import torch
from tiny_florence2 import save_tiny_florence2
from tiny_llava import save_tiny_llava
from tiny_qwen2_5_vl import save_tiny_qwen

from lerobot_oci.cli import main as cli_main
from lerobot_oci.mllm import MLLMConfig, make_backend
from lerobot_oci.mllm.finetune import REPORT_FILE, FinetuneSettings, finetune
from lerobot_oci.mllm.tuning_data import load_tuning_samples, make_tuning_data


@pytest.fixture(scope="module")
def tuning_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("finetune") / "tuning"
    make_tuning_data(out, scenes=2, paraphrases=1, image_size=56)
    return out


@pytest.fixture(scope="module")
def tiny_qwen(tmp_path_factory):
    return save_tiny_qwen(tmp_path_factory.mktemp("tiny_qwen_ft"))


def _weights(folder, backend: str = "qwen2_5_vl") -> dict[str, torch.Tensor]:
    loaded = make_backend(MLLMConfig(backend=backend, model=str(folder)))
    loaded.load_weights()
    return {k: v.clone() for k, v in loaded.model.state_dict().items()}


ALIGNMENT = {
    "qwen2_5_vl": (save_tiny_qwen, ".visual.merger."),
    "llava": (save_tiny_llava, ".multi_modal_projector."),
    "florence2": (save_tiny_florence2, ".multi_modal_projector."),
}


@pytest.mark.parametrize("backend", sorted(ALIGNMENT))
def test_projector_tuning_trains_the_alignment_layers_only(backend, tuning_data, tmp_path):
    torch.set_num_threads(1)
    save_tiny, alignment = ALIGNMENT[backend]
    base, out = save_tiny(tmp_path / "base"), tmp_path / "tuned"
    argv = ["finetune-mllm", f"--data={tuning_data}", f"--out={out}", f"--mllm.backend={backend}",
            f"--mllm.model={base}", "--settings.lr=1e-2", "--kinds=referring"]  # fmt: skip
    assert cli_main(argv) == 0
    before, after = _weights(base, backend), _weights(out, backend)
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(alignment in k for k in changed), sorted(changed)[:5]
    report = json.loads((out / REPORT_FILE).read_text())
    assert report["samples"] == len(load_tuning_samples(tuning_data, ("referring",))) and report["backend"] == backend
    assert len(report["losses"]) == report["samples"], "one loss per sample in the one default epoch"
    assert all(math.isfinite(loss) for loss in report["losses"]), "finite losses (no NaN, no infinity)"


def test_lora_is_merged_into_a_plain_language_model(tiny_qwen, tuning_data, tmp_path):
    torch.set_num_threads(1)
    backend = make_backend(MLLMConfig(backend="qwen2_5_vl", model=str(tiny_qwen)))
    samples = load_tuning_samples(tuning_data, ("rewrite",))[:4]
    finetune(backend, samples, tmp_path / "lora", FinetuneSettings(mode="lora", lr=1e-2, lora_rank=4))
    before, after = _weights(tiny_qwen), _weights(tmp_path / "lora")
    assert set(before) == set(after), "no LoRA tensors are left in the saved model"
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert any(".language_model." in k and "q_proj" in k for k in changed)
    assert not any(".visual.blocks." in k for k in changed), "the vision tower stays frozen"


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="fine-tuning mode"):
        FinetuneSettings(mode="full")
