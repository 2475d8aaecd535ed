"""The `llava` backend on a tiny randomly-initialised LLaVA of the paper's structure (CLIP vision tower, projector,
Llama), with a tokenizer and CLIP image processor built here, all saved and loaded back the real way."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import peft
import pytest
import torch
from conftest import MEMORISE_STEPS, memorise
from tiny_llava import GROUNDED, IMAGE_SIZE, INSTRUCTION, LOOSE_ANSWER, PAPER_ANSWER, PATCH, ROBOT, save_tiny_llava
from transformers import LlavaForConditionalGeneration
from transformers.models.llava.modeling_llava import LlavaMultiModalProjector

from lerobot_oci.instruction import AugmentedInstruction, InstructionFormatError, format_box
from lerobot_oci.mllm import MLLMConfig, make_backend
from lerobot_oci.mllm.base import MLLMConfigurationError
from lerobot_oci.mllm.llava import LlavaBackend, paper_llava_config
from lerobot_oci.mllm.prompts import referring_prompt, rewrite_prompt
from lerobot_oci.mllm.tuning import TuningSample


@pytest.fixture(scope="module")
def tiny_llava(tmp_path_factory) -> Path:
    return save_tiny_llava(tmp_path_factory.mktemp("tiny_llava"))


@pytest.fixture
def one_thread():
    """Tiny matmuls run several times faster on one thread when other tests share the cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def image(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (48, 64, 3), dtype=np.uint8)


def test_the_paper_config_has_256_image_tokens_and_a_1024_to_4096_projector():
    config = paper_llava_config()
    vision, text = config.vision_config, config.text_config
    assert (vision.image_size // vision.patch_size) ** 2 == config.image_seq_length == 256
    assert (vision.hidden_size, vision.num_hidden_layers, vision.patch_size) == (1024, 24, 14)
    assert config.vision_feature_select_strategy == "default", "the CLS token is dropped"
    assert (text.hidden_size, text.num_hidden_layers, text.num_attention_heads) == (4096, 32, 32)
    assert text.intermediate_size == 11008 and config.image_token_index == 32000
    assert text.vocab_size == 32001, "LLaMA-2's 32000 tokens and a row for <image>"
    projector = LlavaMultiModalProjector(config)  # only the projector: the 7B model is never built
    assert (projector.linear_1.in_features, projector.linear_2.out_features) == (1024, 4096)

    sizes = dict(vision_hidden_size=32, vision_layers=2, vision_heads=2, vision_intermediate_size=64)
    sizes |= dict(text_hidden_size=64, text_layers=1, text_heads=4, text_intermediate_size=128)
    tiny = paper_llava_config(image_size=32, patch_size=8, vocab_size=100, **sizes)
    model = LlavaForConditionalGeneration(tiny)
    features = model.get_image_features(pixel_values=torch.zeros(1, 3, 32, 32)).pooler_output
    assert features[0].shape == (tiny.image_seq_length, 64) == (16, 64)
    assert model.get_input_embeddings().num_embeddings == 101 and tiny.image_token_index == 100


def test_ground_reads_the_answer_keeps_the_users_words_and_drops_distractors():
    backend = make_backend(MLLMConfig(backend="llava"))
    assert isinstance(backend, LlavaBackend)
    for answer in (PAPER_ANSWER, " " + LOOSE_ANSWER):
        grounded = backend.ground(answer, INSTRUCTION)
        assert grounded.instruction == INSTRUCTION and grounded.robot_box == ROBOT
        assert [(o.name, o.box, o.direction) for o in grounded.objects] == [
            ("polar bear", (0.396, 0.682, 0.516, 0.786), "bottom"),
            ("blue box", (0.641, 0.302, 1.0, 0.646), "right"),
        ]
    reworded = (
        "Grab the polar bear [0.4, 0.6, 0.5, 0.7]. The polar bear is on the bottom of the robotic arm [0, 0, 1, 0.5]."
    )
    grounded = backend.ground(reworded, INSTRUCTION)
    assert grounded.instruction == INSTRUCTION, "the model's rewording is not kept, its boxes are"
    assert [(o.name, o.box) for o in grounded.objects] == [("polar bear", (0.4, 0.6, 0.5, 0.7))]


@pytest.mark.parametrize(
    ("answer", "message"),
    [
        ("I see a bear and a box.", "grounds none"),
        (
            "Pick up the red cup [0.1, 0.7, 0.2, 0.9]. The red cup is on the left of the robotic arm [0, 0, 1, 1].",
            "none",
        ),
        (PAPER_ANSWER.replace("0.786", "1.786"), r"lie in \[0, 1\]"),
        (PAPER_ANSWER.replace("[0.396, 0.682, 0.516", "[0.600, 0.682, 0.516"), "inverted"),
        (PAPER_ANSWER.replace("on the bottom", "on the north"), "unknown direction"),
        ("", "empty"),
    ],
)
def test_ground_refuses_malformed_answers(answer, message):
    with pytest.raises(InstructionFormatError, match=message):
        make_backend(MLLMConfig(backend="llava")).ground(answer, INSTRUCTION)


def test_prompt_is_llava_15s_conversation_with_or_without_a_chat_template(tiny_llava):
    backend = make_backend(MLLMConfig(backend="llava", model=str(tiny_llava)))
    backend.load_weights()
    templated = backend.prompt(rewrite_prompt(INSTRUCTION))
    assert templated == f"USER: <image>\n{rewrite_prompt(INSTRUCTION)} ASSISTANT:"
    backend.processor.chat_template = None
    assert backend.prompt(rewrite_prompt(INSTRUCTION)) == templated
    box = (0.1, 0.2, 0.3, 0.4)
    referred = AugmentedInstruction.from_boxes("blue box", {"blue box": box}, ROBOT)
    inputs = backend.training_inputs(
        TuningSample("referring", image(), referring_prompt("blue box"), format_box(box), referred)
    )
    image_tokens = (inputs["input_ids"] == backend.model.config.image_token_index).sum()
    assert image_tokens == (IMAGE_SIZE // PATCH) ** 2, "the processor expands <image> to the 16 patch tokens"
    labelled = inputs["input_ids"][inputs["labels"] != -100]
    assert backend.processor.tokenizer.decode(labelled, skip_special_tokens=True) == format_box(box), "only the answer"


def test_fine_tuned_llava_augments_end_to_end_and_offloads(tiny_llava, tmp_path, one_thread):
    sample = TuningSample("rewrite", image(), rewrite_prompt(INSTRUCTION), PAPER_ANSWER, GROUNDED)
    trainer = make_backend(MLLMConfig(backend="llava", model=str(tiny_llava)))
    trainer.load_weights()
    model = trainer.model.train()
    inputs = trainer.training_inputs(sample)
    answer_tokens = (inputs["labels"] != -100).sum().item()
    assert inputs["labels"][0, -1] == trainer.processor.tokenizer.eos_token_id, "the answer ends with EOS"
    loss = memorise(model, inputs, lr=2e-3)
    assert loss < 0.05, f"the tiny LLaVA did not fit one sample in {MEMORISE_STEPS} steps (loss {loss:.3f})"
    model.save_pretrained(tmp_path)
    trainer.processor.save_pretrained(tmp_path)

    config = MLLMConfig(backend="llava", model=str(tmp_path), embedding_tokens=4, max_new_tokens=answer_tokens + 8)
    backend = make_backend(config)
    grounded = backend.augment({"left": sample.image, "right": image(1)}, INSTRUCTION)
    assert grounded.instruction == INSTRUCTION and grounded.robot_box == ROBOT
    assert [(o.name, o.box, o.direction) for o in grounded.objects] == [
        (o.name, o.box, o.direction) for o in GROUNDED.objects
    ]
    assert grounded.embedding.shape == (4, 64) == (config.embedding_tokens, backend.embedding_dim)
    first, hidden = backend.answer(sample.image, INSTRUCTION)
    assert backend.answer(sample.image, INSTRUCTION)[0] == first == PAPER_ANSWER, "greedy decoding is deterministic"
    assert hidden.shape == (inputs["input_ids"].shape[1], 64), "states over the prompt, the answer and its EOS"

    assert backend.weight_bytes > 0
    backend.offload()
    assert backend.model is None and backend.weight_bytes == 0
    again = backend.augment({"left": sample.image}, INSTRUCTION)
    assert backend.model is not None and again.to_text() == grounded.to_text()
    np.testing.assert_allclose(again.embedding, grounded.embedding, atol=1e-5)


def test_projector_only_tuning_and_lora_target_the_right_layers(tiny_llava):
    backend = make_backend(MLLMConfig(backend="llava", model=str(tiny_llava)))
    assert len(backend.lora_target_modules) == 2 * 4, "read from the config before the weights are loaded"
    backend.load_weights()
    model = backend.model
    backend.freeze_all_but_alignment()
    trainable = [name for name, p in model.named_parameters() if p.requires_grad]
    assert trainable and all(name.startswith("model.multi_modal_projector.") for name in trainable)

    lora = peft.get_peft_model(model, peft.LoraConfig(target_modules=list(backend.lora_target_modules)))
    adapted = [name for name, module in lora.named_modules() if isinstance(module, peft.tuners.lora.LoraLayer)]
    assert len(adapted) == 2 * 4 and all(".language_model.layers." in name for name in adapted)
    assert not any("vision_tower" in name for name in adapted), "the CLIP tower stays frozen"


def test_weights_that_are_not_there_stop_the_run_with_one_line(tmp_path):
    with pytest.raises(MLLMConfigurationError, match="no folder of 'llava' weights"):
        make_backend(MLLMConfig(backend="llava", model=str(tmp_path / "nowhere")))
    backend = make_backend(MLLMConfig(backend="llava", model=str(tmp_path)))  # a folder, but no checkpoint in it
    with pytest.raises(MLLMConfigurationError, match="cannot load the 'llava' weights"):
        backend.load_weights()
