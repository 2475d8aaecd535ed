"""The `qwen2_5_vl` backend on a tiny randomly-initialised Qwen2.5-VL, saved and loaded the real way."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import assert_only_alignment_trainable, memorise
from tiny_qwen2_5_vl import INSTRUCTION, MAX_PIXELS, MIN_PIXELS, ROBOT, TARGET, save_tiny_qwen
from transformers.models.qwen2_vl.image_processing_qwen2_vl import smart_resize

from lerobot_oci.instruction import AugmentedInstruction, InstructionFormatError
from lerobot_oci.mllm import MLLMConfig, make_backend
from lerobot_oci.mllm.prompts import rewrite_prompt
from lerobot_oci.mllm.qwen2_5_vl import Qwen25VLBackend
from lerobot_oci.mllm.tuning import TuningSample


@pytest.fixture(scope="module")
def tiny_qwen(tmp_path_factory) -> Path:
    return save_tiny_qwen(tmp_path_factory.mktemp("tiny_qwen2_5_vl"))


def _backend(folder: Path, **kwargs) -> Qwen25VLBackend:
    backend = make_backend(MLLMConfig(backend="qwen2_5_vl", model=str(folder), **kwargs))
    assert isinstance(backend, Qwen25VLBackend)
    return backend


def _image(height: int = 56, width: int = 56) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (height, width, 3), dtype=np.uint8)


ROBOT_TEXT = "[0.052, 0.000, 0.552, 0.342]"
BEAR_TEXT = "[0.396, 0.682, 0.516, 0.786]"
BOX_TEXT = "[0.641, 0.302, 1.000, 0.646]"


def _assert_target(grounded: AugmentedInstruction) -> None:
    assert grounded.instruction == INSTRUCTION
    assert grounded.robot_box == ROBOT
    assert [(o.name, o.box, o.direction) for o in grounded.objects] == [
        ("polar bear", (0.396, 0.682, 0.516, 0.786), "bottom"),
        ("blue box", (0.641, 0.302, 1.0, 0.646), "right"),
    ]


def test_ground_reads_the_paper_form_keeps_the_users_words_and_drops_distractors(caplog):
    backend = _backend(Path("unused"))
    _assert_target(backend.ground(TARGET.to_text(), INSTRUCTION))
    with_distractor = (
        f"Pick up the polar bear {BEAR_TEXT} to the blue box {BOX_TEXT}. The red block is at [0.100, 0.700, 0.200, "
        f"0.800]. The polar bear is on the bottom of the robotic arm {ROBOT_TEXT}. The blue box is on the right "
        f"side of the robotic arm {ROBOT_TEXT}. The red block is on the bottom-left of the robotic arm {ROBOT_TEXT}."
    )
    _assert_target(backend.ground(with_distractor, INSTRUCTION))
    reworded = (
        f"Pick the polar bear {BEAR_TEXT} and put it in the blue box {BOX_TEXT}. The polar bear is on the bottom "
        f"of the robotic arm {ROBOT_TEXT}. The blue box is on the right of the robotic arm {ROBOT_TEXT}."
    )
    _assert_target(backend.ground(reworded, INSTRUCTION))
    assert "reworded" in caplog.text
    assert backend.ground(INSTRUCTION + ".", INSTRUCTION) == AugmentedInstruction.plain(INSTRUCTION)


def test_ground_reads_qwen_grounding_json_in_resized_pixels():
    backend = _backend(Path("unused"))
    backend.resized_size = (644, 476)  # a 640x480 frame after smart_resize
    answer = """```json
[
\t{"bbox_2d": [33, 0, 355, 163], "label": "robotic arm"},
\t{"bbox_2d": [255, 325, 332, 374], "label": "polar bear"},
\t{"bbox_2d": [64, 333, 129, 381], "label": "red block"},
\t{"bbox_2d": [413, 144, 644, 307], "label": "blue box"}
]
```"""
    grounded = backend.ground(answer, INSTRUCTION)
    assert grounded.instruction == INSTRUCTION
    assert grounded.robot_box == (0.051, 0.0, 0.551, 0.342)
    assert [(o.name, o.box, o.direction) for o in grounded.objects] == [
        ("polar bear", (0.396, 0.683, 0.516, 0.786), "bottom"),
        ("blue box", (0.641, 0.303, 1.0, 0.645), "right"),
    ]
    bare = '{"bbox_2d": [33, 0, 355, 163], "label": "robotic arm"}'  # one box, unfenced: the robot only
    assert backend.ground(bare, INSTRUCTION) == AugmentedInstruction(INSTRUCTION, [], (0.051, 0.0, 0.551, 0.342))
    bare = f'[{bare}, {{"bbox_2d": [255, 325, 332, 374], "label": "bear"}}]'
    assert [o.name for o in backend.ground(bare, "pick up the polar bear").objects] == ["bear"]


@pytest.mark.parametrize(
    "answer",
    [
        "zzkq 0.3 ]] [[ robotic",
        f"Pick up the polar bear [0.396, 0.682, 1.516, 0.786]. The polar bear is on the bottom of the robotic arm "
        f"{ROBOT_TEXT}.",
        f"Pick up the polar bear [0.516, 0.682, 0.396, 0.786]. The polar bear is on the bottom of the robotic arm "
        f"{ROBOT_TEXT}.",
        f"Pick up the polar bear {BEAR_TEXT}. The polar bear is on the north of the robotic arm {ROBOT_TEXT}.",
        '```json\n[{"bbox_2d": [33, 0, 355, 163], "label": "robotic arm"}, {"bbox_2d": [255, 325, 999, 374], '
        '"label": "polar bear"}]\n```',
        '```json\n[{"bbox_2d": [355, 0, 33, 163], "label": "robotic arm"}]\n```',
        '[{"bbox_2d": [255, 325, 332, 374], "label": "polar bear"}]',
        '[{"bbox_2d": [255, 325, 332], "label": "polar bear"}, {"bbox_2d": [0, 0, 9, 9], "label": "robotic arm"}]',
        '[{"box": [255, 325, 332, 374]}]',
        '```json\n[{"bbox_2d": [255, 325, 33\n```',
        '"polar bear"',
    ],
)
def test_ground_refuses_malformed_answers(answer):
    backend = _backend(Path("unused"))
    backend.resized_size = (644, 476)
    with pytest.raises(InstructionFormatError):
        backend.ground(answer, INSTRUCTION)


def test_resized_size_is_the_processors_grid(tiny_qwen):
    backend = _backend(tiny_qwen, max_new_tokens=2)
    backend.load_weights()
    height, width = 70, 120
    backend.answer(_image(height, width), INSTRUCTION)
    expected_height, expected_width = smart_resize(height, width, 28, MIN_PIXELS, MAX_PIXELS)
    assert backend.resized_size == (expected_width, expected_height)
    assert expected_width != expected_height
    assert backend.hidden_size(backend.model.config) == 32 == backend.embedding_dim


def test_tuned_model_augments_end_to_end_and_reloads_after_offload(tiny_qwen, tmp_path):
    torch.set_num_threads(1)
    tuner = _backend(tiny_qwen)
    tuner.load_weights()
    image = _image()
    sample = TuningSample("rewrite", image, rewrite_prompt(INSTRUCTION), TARGET.to_text(), TARGET)
    inputs = tuner.training_inputs(sample)
    prompt = tuner.prompt_inputs(image, rewrite_prompt(INSTRUCTION))["input_ids"]
    assert torch.equal(inputs["input_ids"][:, : prompt.shape[1]], prompt)
    assert (inputs["labels"][:, : prompt.shape[1]] == -100).all()
    assert (inputs["labels"][:, prompt.shape[1] :] != -100).all()
    model = tuner.model
    assert memorise(model, inputs, lr=3e-3) < 0.05
    tuned = tmp_path / "tuned"
    model.save_pretrained(tuned)
    tuner.processor.save_pretrained(tuned)

    backend = _backend(tuned, embedding_tokens=8)
    grounded = backend.augment({"left": image}, INSTRUCTION)
    _assert_target(grounded)
    assert grounded.embedding.shape == (8, 32)
    with torch.inference_mode():
        first, hidden = backend.answer(image, INSTRUCTION)
        second, _ = backend.answer(image, INSTRUCTION)
    assert first == second == TARGET.to_text()
    assert hidden.shape == (inputs["input_ids"].shape[1], 32)

    assert backend.weight_bytes > 0
    backend.offload()
    assert backend.model is None and backend.weight_bytes == 0
    again = backend.augment({"left": image}, INSTRUCTION)
    assert backend.model is not None
    _assert_target(again)
    np.testing.assert_allclose(again.embedding, grounded.embedding, atol=1e-5)


def test_projector_only_and_lora_targets(tiny_qwen):
    from peft import LoraConfig, get_peft_model

    backend = _backend(tiny_qwen)
    backend.load_weights()
    model = backend.model
    assert_only_alignment_trainable(backend)

    peft_model = get_peft_model(model, LoraConfig(target_modules=list(backend.lora_target_modules)))
    adapted = [name for name, module in peft_model.named_modules() if hasattr(module, "lora_A")]
    assert adapted and all(".language_model." in name for name in adapted)
