"""The Florence-2 backend on a tiny randomly-initialised Florence-2 (DaViT + BART) saved and loaded the real way."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import assert_only_alignment_trainable, memorise
from tiny_florence2 import BEAR, BLUE_BOX, IMAGE_TOKENS, INSTRUCTION, ROBOT, WIDTH, save_tiny_florence2

from lerobot_oci.instruction import AugmentedInstruction, InstructionFormatError
from lerobot_oci.mllm import make_backend
from lerobot_oci.mllm.base import MLLMConfig
from lerobot_oci.mllm.florence2 import LOCATION_BINS, Florence2Backend
from lerobot_oci.mllm.tuning import TuningSample


@pytest.fixture(scope="module")
def tiny_florence2(tmp_path_factory) -> Path:
    return save_tiny_florence2(tmp_path_factory.mktemp("tiny_florence2"))


def _backend(folder: Path) -> Florence2Backend:
    backend = make_backend(MLLMConfig(backend="florence2", model=str(folder)))
    assert isinstance(backend, Florence2Backend)
    backend.load_weights()
    return backend


def _image() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, size=(40, 48, 3), dtype=np.uint8)


def _sample() -> TuningSample:
    grounded = AugmentedInstruction.from_boxes(INSTRUCTION, {"polar bear": BEAR, "blue box": BLUE_BOX}, ROBOT)
    return TuningSample("rewrite", _image(), INSTRUCTION, grounded.to_text(), grounded)


def _random_box(rng: np.random.Generator) -> tuple[float, float, float, float]:
    (xmin, xmax), (ymin, ymax) = np.sort(rng.random((2, 2)), axis=1).tolist()
    return xmin, ymin, xmax, ymax


def _loc(*bins: int) -> str:
    return "".join(f"<loc_{b}>" for b in bins)


def test_ground_reads_florence_phrase_grounding(tiny_florence2):
    backend = _backend(tiny_florence2)
    answer = (
        f"</s><s>the polar bear{_loc(396, 682, 516, 786)}the blue box{_loc(641, 302, 999, 646, 10, 10, 20, 20)}"
        f"a red ball{_loc(100, 100, 200, 200)}the robotic arm{_loc(52, 0, 552, 342)}</s>"
    )
    grounded = backend.ground(answer, INSTRUCTION)
    assert grounded.instruction == INSTRUCTION
    assert [(o.name, o.box, o.direction) for o in grounded.objects] == [
        ("polar bear", BEAR, "bottom"),
        ("blue box", BLUE_BOX, "right"),  # the first of its boxes
    ]
    assert grounded.robot_box == ROBOT
    assert grounded.to_text().startswith("Pick up the polar bear [0.397, 0.682, 0.516, 0.786] and put it in the")
    # Any case and article in the answer; the name is kept as the instruction writes it.
    shouted = backend.ground(
        f"</s><s>The Polar Bear{_loc(396, 682, 516, 786)}robotic arm{_loc(52, 0, 552, 342)}", INSTRUCTION
    )
    assert [(o.name, o.box) for o in shouted.objects] == [("polar bear", BEAR)]

    robot = f"robotic arm{_loc(52, 0, 552, 342)}"
    malformed = [
        "</s><s>A kitchen with a microwave.</s>",  # a caption, nothing grounded
        f"</s><s>the polar bear{_loc(396, 682, 516, 786)}</s>",  # no robot
        f"</s><s>a red ball{_loc(100, 100, 200, 200)}{robot}</s>",  # only a distractor
        f"</s><s>polar bear{_loc(396, 682, 1500, 786)}{robot}</s>",  # outside the image (no such bin)
        f"</s><s>polar bear{_loc(516, 682, 396, 786)}{robot}</s>",  # inverted
        # The paper's text form carries directions, Florence-2's never does: not an answer of this model.
        "Pick up the polar bear [0.1, 0.1, 0.2, 0.2]. The polar bear is on the sideways of the robotic arm.",
    ]
    for answer in malformed:
        with pytest.raises(InstructionFormatError):
            backend.ground(answer, INSTRUCTION)


def test_location_target_round_trips_within_a_bin(tiny_florence2):
    backend = _backend(tiny_florence2)
    rng = np.random.default_rng(1)
    for _ in range(20):
        bear, blue_box, robot = (_random_box(rng) for _ in range(3))
        grounded = AugmentedInstruction.from_boxes(INSTRUCTION, {"polar bear": bear, "blue box": blue_box}, robot)
        target = backend.location_target(grounded)
        assert re.fullmatch(r"polar bear(<loc_\d+>){4}blue box(<loc_\d+>){4}robotic arm(<loc_\d+>){4}", target)
        back = backend.ground(f"</s><s>{target}</s>", INSTRUCTION)
        assert [o.name for o in back.objects] == ["polar bear", "blue box"]
        got = [o.box for o in back.objects] + [back.robot_box]
        assert np.allclose(got, [bear, blue_box, robot], atol=1.0 / LOCATION_BINS)


def test_finetuned_tiny_florence2_augments_end_to_end(tiny_florence2, tmp_path):
    torch.set_num_threads(1)
    folder = shutil.copytree(tiny_florence2, tmp_path / "tuned")
    backend = _backend(folder)
    sample = _sample()
    inputs = backend.training_inputs(sample)
    assert inputs["input_ids"][0].tolist().count(backend.processor.image_token_id) == IMAGE_TOKENS

    model = backend.model
    loss = memorise(model, inputs, lr=3e-3)
    assert loss < 0.05, f"the tiny model did not learn the sample (loss {loss:.3f})"
    model.save_pretrained(folder)

    with torch.inference_mode():
        first, hidden = backend.answer(sample.image, INSTRUCTION)
        second, _ = backend.answer(sample.image, INSTRUCTION)
    assert first == second == f"</s><s>{backend.location_target(sample.grounded)}</s>"
    assert hidden.shape == (inputs["input_ids"].shape[1], WIDTH)  # image and prompt tokens

    augmented = backend.augment({"left": sample.image}, INSTRUCTION)
    assert augmented.to_record() == sample.grounded.to_record()  # names, exact boxes, directions, robot box
    assert augmented.to_text() == sample.target
    assert augmented.embedding.shape == (backend.config.embedding_tokens, WIDTH)
    assert backend.embedding_dim == WIDTH

    backend.offload()
    assert backend.model is None and backend.weight_bytes == 0
    reloaded = backend.augment({"left": sample.image}, INSTRUCTION)
    assert backend.model is not None and backend.weight_bytes > 0
    assert reloaded.to_record() == augmented.to_record()
    np.testing.assert_allclose(reloaded.embedding, augmented.embedding, atol=1e-5)


def test_projector_only_and_lora_setups(tiny_florence2):
    from peft import LoraConfig, get_peft_model

    backend = _backend(tiny_florence2)
    model = backend.model
    assert_only_alignment_trainable(backend)
    inputs = backend.training_inputs(_sample())
    output = model(**inputs)
    # The loss scores each decoder position against its own label (not the next one's, see `load`).
    expected = torch.nn.functional.cross_entropy(output.logits[0], inputs["labels"][0])
    assert torch.allclose(output.loss, expected)
    output.loss.backward()
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)

    lora = get_peft_model(_backend(tiny_florence2).model, LoraConfig(target_modules=list(backend.lora_target_modules)))
    adapted = [name for name, p in lora.named_parameters() if p.requires_grad]
    assert adapted and all("language_model" in name and "lora_" in name for name in adapted)
