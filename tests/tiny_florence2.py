"""A tiny randomly-initialised Florence-2 (DaViT + BART) with its processor, saved the real way, for the tests."""

from __future__ import annotations

from pathlib import Path

import torch
from tokenizers import AddedToken, Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import (
    CLIPImageProcessor,
    Florence2Config,
    Florence2ForConditionalGeneration,
    Florence2Processor,
    PreTrainedTokenizerFast,
)

from lerobot_oci.mllm.florence2 import LOCATION_BINS, grounding_caption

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
