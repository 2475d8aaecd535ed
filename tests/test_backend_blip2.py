"""The `blip2` backend on a tiny random BLIP-2 of the real architecture (ViT, Q-Former, OPT), built and saved
here and loaded by path: the instruction stays as written, the embedding is the language model's final layer."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from random_llava import make_llava_tokenizer
from transformers import (
    Blip2Config,
    Blip2ForConditionalGeneration,
    Blip2Processor,
    Blip2QFormerConfig,
    Blip2VisionConfig,
    BlipImageProcessor,
    OPTConfig,
)

from lerobot_oci.mllm import MLLMConfig, make_backend
from lerobot_oci.mllm.base import MLLMConfigurationError
from lerobot_oci.mllm.blip2 import blip2_question
from lerobot_oci.mllm.tuning import TuningSample

QUERY_TOKENS = 4


@pytest.fixture(scope="module")
def tiny_blip2(tmp_path_factory):
    tokenizer = make_llava_tokenizer((blip2_question("open the microwave door"),))
    image_token = tokenizer.convert_tokens_to_ids("<image>")
    config = Blip2Config(
        vision_config=Blip2VisionConfig(
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=1,
            num_attention_heads=2,
            image_size=32,
            patch_size=8,
        ).to_dict(),
        qformer_config=Blip2QFormerConfig(
            hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64, encoder_hidden_size=32
        ).to_dict(),
        text_config=OPTConfig(
            hidden_size=48,
            ffn_dim=96,
            num_hidden_layers=1,
            num_attention_heads=2,
            vocab_size=len(tokenizer),
            word_embed_proj_dim=48,
            bos_token_id=tokenizer.bos_token_id,
            eos_token_id=tokenizer.eos_token_id,
            pad_token_id=tokenizer.pad_token_id,
        ).to_dict(),
        num_query_tokens=QUERY_TOKENS,
        image_token_index=image_token,
    )
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("blip2")
    Blip2ForConditionalGeneration(config).save_pretrained(folder)
    image_processor = BlipImageProcessor(size={"height": 32, "width": 32})
    Blip2Processor(image_processor=image_processor, tokenizer=tokenizer, num_query_tokens=QUERY_TOKENS).save_pretrained(
        folder
    )
    return folder


def test_blip2_keeps_the_instruction_and_gives_its_final_layer_embedding(tiny_blip2):
    backend = make_backend(MLLMConfig(backend="blip2", model=str(tiny_blip2), max_new_tokens=4, embedding_tokens=3))
    assert backend.embedding_dim == 48
    image = np.random.default_rng(0).integers(0, 255, (40, 40, 3), dtype=np.uint8)
    first = backend.augment({"left": image}, "open the microwave door")
    assert first.to_text() == "open the microwave door" and first.objects == []
    assert first.embedding.shape == (3, 48) and np.abs(first.embedding).sum() > 0
    again = backend.augment({"left": image}, "open the microwave door")
    np.testing.assert_array_equal(again.embedding, first.embedding)  # greedy: deterministic
    other = backend.augment({"left": 255 - image}, "open the microwave door")
    assert not np.allclose(other.embedding, first.embedding), "the embedding reads the image"
    assert backend.weight_bytes > 0
    backend.offload()
    assert backend.weight_bytes == 0


def test_blip2_alignment_layers_are_its_qformer_and_projection_and_it_refuses_tuning(tiny_blip2):
    backend = make_backend(MLLMConfig(backend="blip2", model=str(tiny_blip2)))
    backend.load_weights()
    trainable = {id(p) for p in backend.freeze_all_but_alignment()}
    assert trainable == {
        id(p) for m in (backend.model.qformer, backend.model.language_projection) for p in m.parameters()
    }
    sample = TuningSample.__new__(TuningSample)
    with pytest.raises(ValueError, match="BLIP-2 as released"):
        backend.training_inputs(sample)


def test_blip2_without_weights_fails_clearly(tmp_path):
    with pytest.raises(MLLMConfigurationError, match="no folder of 'blip2' weights"):
        make_backend(MLLMConfig(backend="blip2", model=str(tmp_path / "missing")))
    backend = make_backend(MLLMConfig(backend="blip2", model=str(tmp_path)))  # a folder without a checkpoint
    with pytest.raises(MLLMConfigurationError, match="cannot read the 'blip2' config"):
        _ = backend.embedding_dim
