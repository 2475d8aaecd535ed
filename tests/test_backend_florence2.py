"""The Florence-2 backend on a tiny randomly-initialised Florence-2 (DaViT + BART) saved and loaded the real way."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import assert_only_alignment_trainable, memorise
from tokenizers import AddedToken, Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import (
    CLIPImageProcessor,
    Florence2Config,
    Florence2ForConditionalGeneration,
    Florence2Processor,
    PreTrainedTokenizerFast,
)

from lerobot_oci.instruction import AugmentedInstruction, InstructionFormatError
from lerobot_oci.mllm import make_backend
from lerobot_oci.mllm.base import MLLMConfig
from lerobot_oci.mllm.florence2 import LOCATION_BINS, Florence2Backend, grounding_caption
from lerobot_oci.mllm.tuning import TuningSample

IMAGE_SIZE = 32
PATCH_STRIDES = (4, 2)
IMAGE_TOKENS = (IMAGE_SIZE // (PATCH_STRIDES[0] * PATCH_STRIDES[1])) ** 2 + 1  # the grid plus one temporal token
WIDTH = 32
INSTRUCTION = "Pick up the polar bear and put it in the blue box"
# Bin centres, so the boxes survive Florence's quantisation exactly and their directions cannot flip.
BEAR = (0.3965, 0.6825, 0.5165, 0.7865)
BLUE_BOX = (0.6415, 0.3025, 0.9995, 0.6465)
ROBOT = (0.0525, 0.0005, 0.5525, 0.3425)


def _tokenizer() -> PreTrainedTokenizerFast:
    """A byte-level BPE as BART's, with Florence-2's special tokens: `<s>`, `<pad>`, `</s>` at BART's ids 0-2
    (the model's BOS, pad and EOS/decoder start), `<image>` (the processor's `image_token`) and the 1000
    location tokens as special tokens, as Florence-2's tokenizer has them."""
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=400,
        special_tokens=["<s>", "<pad>", "</s>", "<unk>"],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
    )
    corpus = [f"Locate the phrases in the caption: {grounding_caption(INSTRUCTION)}", "polar bear blue box robotic arm"]
    tok.train_from_iterator(corpus * 20, trainer)
    tok.add_special_tokens([AddedToken(f"<loc_{i}>", normalized=False) for i in range(LOCATION_BINS)])
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        bos_token="<s>",
        eos_token="</s>",
        pad_token="<pad>",
        unk_token="<unk>",
        extra_special_tokens={"image_token": "<image>"},
    )


def save_tiny_florence2(folder: Path) -> Path:
    """Processor (CLIP image processor resizing without a crop, as Florence-2's; the real post-processor config
    for phrase grounding) and a 2-stage DaViT + 2+2-layer BART at width 32, written with `save_pretrained`."""
    tokenizer = _tokenizer()
    image_processor = CLIPImageProcessor(
        size={"height": IMAGE_SIZE, "width": IMAGE_SIZE}, do_center_crop=False, image_seq_length=IMAGE_TOKENS
    )
    post_processor_config = {"phrase_grounding": {"banned_grounding_tokens": ["it", "them", "the image"]}}
    Florence2Processor(image_processor, tokenizer, post_processor_config=post_processor_config).save_pretrained(folder)
    text_config = dict(
        model_type="bart",
        vocab_size=len(tokenizer),
        d_model=WIDTH,
        encoder_layers=2,
        decoder_layers=2,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        encoder_ffn_dim=64,
        decoder_ffn_dim=64,
        max_position_embeddings=256,  # room for `max_new_tokens`
        dropout=0.0,
        attention_dropout=0.0,
        activation_dropout=0.0,
        bos_token_id=0,
        pad_token_id=1,
        eos_token_id=2,
        decoder_start_token_id=2,
    )
    vision_config = dict(
        depths=(1, 1),
        patch_size=(7, 3),
        patch_stride=PATCH_STRIDES,
        patch_padding=(3, 1),
        patch_prenorm=(False, True),
        embed_dim=(16, 32),
        num_heads=(1, 2),
        num_groups=(1, 2),
        window_size=4,
        drop_path_rate=0.0,
        projection_dim=WIDTH,
    )
    config = Florence2Config(
        text_config=text_config, vision_config=vision_config, image_token_id=tokenizer.image_token_id
    )
    torch.manual_seed(0)
    Florence2ForConditionalGeneration(config).save_pretrained(folder)
    return folder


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
