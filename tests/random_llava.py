"""A LLaVA folder of the paper's architecture with random weights, for machines that cannot download weights.

Tests build tiny ones to run the `llava` backend end to end; `examples/benchmark_mllm.py` builds a larger one
to measure offloading and latency (so it lives with the tests and is not shipped in the package). Its answers
are noise until it is tuned: it exercises the real loading, generation, parsing and memory paths, never stands
in for the real model's output.
"""

from __future__ import annotations

from pathlib import Path

import torch
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
from transformers import CLIPImageProcessor, LlavaForConditionalGeneration, LlavaProcessor, PreTrainedTokenizerFast

from lerobot_oci.instruction import AugmentedInstruction
from lerobot_oci.mllm.llava import paper_llava_config
from lerobot_oci.mllm.prompts import referring_prompt, rewrite_prompt

LLAVA_CHAT_TEMPLATE = (  # llava-hf/llava-1.5-7b-hf's chat template
    "{% for message in messages %}{% if message['role'] != 'system' %}{{ message['role'].upper() + ': '}}{% endif %}"
    "{# Render all images first #}{% for content in message['content'] | selectattr('type', 'equalto', 'image') %}"
    "{{ '<image>\n' }}{% endfor %}{# Render all text next #}{% if message['role'] != 'assistant' %}"
    "{% for content in message['content'] | selectattr('type', 'equalto', 'text') %}{{ content['text'] + ' '}}"
    "{% endfor %}{% else %}{% for content in message['content'] | selectattr('type', 'equalto', 'text') %}"
    "{% generation %}{{ content['text'] + ' '}}{% endgeneration %}{% endfor %}{% endif %}{% endfor %}"
    "{% if add_generation_prompt %}{{ 'ASSISTANT:' }}{% endif %}"
)
_EXAMPLE = AugmentedInstruction.from_boxes(
    "Pick up the polar bear to the blue box",
    {"polar bear": (0.396, 0.682, 0.516, 0.786), "blue box": (0.641, 0.302, 1.0, 0.646)},
    (0.052, 0.0, 0.552, 0.342),
)


def make_llava_tokenizer(extra_texts: tuple[str, ...] = ()) -> PreTrainedTokenizerFast:
    """A Llama-style BPE (metaspace, single digits, BOS prepended) with `<image>`, trained on the prompts and an
    augmented instruction (plus `extra_texts`)."""
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.Metaspace(), pre_tokenizers.Digits(True)])
    tok.decoder = decoders.Metaspace()
    trainer = trainers.BpeTrainer(vocab_size=400, special_tokens=["<unk>", "<s>", "</s>", "<pad>", "<image>"])
    corpus = [f"USER: \n{rewrite_prompt(_EXAMPLE.instruction)} ASSISTANT:", referring_prompt("blue box")]
    tok.train_from_iterator([*corpus, _EXAMPLE.to_text(), *extra_texts, "0123456789"], trainer)
    tok.post_processor = processors.TemplateProcessing(single="<s> $A", special_tokens=[("<s>", 1)])
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, bos_token="<s>", eos_token="</s>", unk_token="<unk>", pad_token="<pad>"
    )


def save_random_llava(
    folder: str | Path,
    image_size: int = 32,
    patch_size: int = 8,
    vision_hidden_size: int = 32,
    vision_layers: int = 2,
    text_hidden_size: int = 64,
    text_layers: int = 2,
    extra_texts: tuple[str, ...] = (),
    seed: int = 0,
) -> Path:
    """Write model and processor with `save_pretrained`; the `llava` backend loads the folder by path."""
    tokenizer = make_llava_tokenizer(extra_texts)
    image_processor = CLIPImageProcessor(
        size={"shortest_edge": image_size}, crop_size={"height": image_size, "width": image_size}
    )
    processor = LlavaProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        patch_size=patch_size,
        vision_feature_select_strategy="default",
        num_additional_image_tokens=1,
        chat_template=LLAVA_CHAT_TEMPLATE,
    )
    config = paper_llava_config(
        image_size=image_size,
        patch_size=patch_size,
        vision_hidden_size=vision_hidden_size,
        vision_layers=vision_layers,
        vision_heads=max(vision_hidden_size // 16, 1),
        vision_intermediate_size=2 * vision_hidden_size,
        text_hidden_size=text_hidden_size,
        text_layers=text_layers,
        text_heads=max(text_hidden_size // 16, 1),
        text_intermediate_size=2 * text_hidden_size,
        vocab_size=len(tokenizer),
        image_token_index=tokenizer.convert_tokens_to_ids("<image>"),
    )
    config.text_config.eos_token_id = tokenizer.eos_token_id
    config.text_config.bos_token_id = tokenizer.bos_token_id
    torch.manual_seed(seed)
    folder = Path(folder)
    LlavaForConditionalGeneration(config).save_pretrained(folder)
    processor.save_pretrained(folder)
    return folder
