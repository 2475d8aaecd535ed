"""LLaVA, the paper's own position-aware MLLM: a CLIP ViT-L/14 vision tower, a projector from its patch grid to the
language model's width, and LLaMA-2-7B; the paper fine-tunes only the projector (LoRA optional).

The backend runs transformers' native `LlavaForConditionalGeneration` with a `LlavaProcessor` (CLIP image
processor + Llama tokenizer). It asks in LLaVA-1.5's conversation form, `USER: <image>\\n{question} ASSISTANT:`,
and reads the answer as the paper's augmented instruction text. `paper_llava_config` builds the paper's
architecture (224 px, 256 image tokens) for users who assemble it from CLIP and LLaMA-2 weights.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from transformers import CLIPVisionConfig, LlamaConfig, LlavaConfig

from lerobot_oci.instruction import AugmentedInstruction, InstructionFormatError, refers_to
from lerobot_oci.mllm.pretrained import PretrainedBackend
from lerobot_oci.mllm.prompts import rewrite_prompt
from lerobot_oci.mllm.tuning import TuningSample


def paper_llava_config(
    image_size: int = 224,
    patch_size: int = 14,
    vision_hidden_size: int = 1024,
    vision_layers: int = 24,
    vision_heads: int = 16,
    vision_intermediate_size: int = 4096,
    text_hidden_size: int = 4096,
    text_layers: int = 32,
    text_heads: int = 32,
    text_intermediate_size: int = 11008,
    vocab_size: int = 32000,
    image_token_index: int | None = None,
) -> LlavaConfig:
    """The paper's MLLM: CLIP ViT-L/14 at 224 px (16x16 patches of width 1024, CLS dropped: 256 image tokens),
    a projector to 4096, and LLaMA-2-7B. The size arguments give smaller models of the same structure.

    `<image>` defaults to the first id after the language model's vocabulary (32000, as llava-hf numbers it), and
    the embedding table grows to hold it; pass `image_token_index` when the tokenizer already has the token.
    """
    image_token_index = vocab_size if image_token_index is None else image_token_index
    vision = CLIPVisionConfig(
        image_size=image_size,
        patch_size=patch_size,
        hidden_size=vision_hidden_size,
        num_hidden_layers=vision_layers,
        num_attention_heads=vision_heads,
        intermediate_size=vision_intermediate_size,
    )
    text = LlamaConfig(
        hidden_size=text_hidden_size,
        num_hidden_layers=text_layers,
        num_attention_heads=text_heads,
        num_key_value_heads=text_heads,
        intermediate_size=text_intermediate_size,
        vocab_size=max(vocab_size, image_token_index + 1),
        max_position_embeddings=4096,
        rms_norm_eps=1e-5,
    )
    return LlavaConfig(
        vision_config=vision,
        text_config=text,
        image_token_index=image_token_index,
        image_seq_length=(image_size // patch_size) ** 2,
        vision_feature_select_strategy="default",
        vision_feature_layer=-2,
    )


class LlavaBackend(PretrainedBackend):
    """LLaVA rewriting the instruction into the paper's augmented form, read back with `from_text`."""

    name = "llava"
    default_model = "llava-hf/llava-1.5-7b-hf"

    @property
    def lora_target_modules(self) -> tuple[str, ...]:  # type: ignore[override]
        """The Llama attention projections of every decoder layer, named by their path under `language_model`:
        the bare `q_proj`/`k_proj`/`v_proj` would also adapt the CLIP tower, which the paper keeps frozen."""
        if self.model is not None:
            text_config = self.model.config.text_config
        else:
            from transformers import AutoConfig

            text_config = AutoConfig.from_pretrained(self.model_ref).text_config
        return tuple(
            f"language_model.layers.{layer}.self_attn.{projection}"
            for layer in range(text_config.num_hidden_layers)
            for projection in ("q_proj", "k_proj", "v_proj", "o_proj")
        )

    def load(self, model_ref: str) -> tuple[Any, Any]:
        from transformers import LlavaForConditionalGeneration, LlavaProcessor

        # An explicit dtype: transformers' default ("auto") would take the checkpoint's float16, slow on CPU.
        model = LlavaForConditionalGeneration.from_pretrained(model_ref, dtype=self.config.torch_dtype)
        return model, LlavaProcessor.from_pretrained(model_ref)

    def hidden_size(self, model_config: Any) -> int:
        return model_config.text_config.hidden_size

    def prompt(self, question: str) -> str:
        """LLaVA-1.5's conversation around `question`: the processor's chat template when it has one (llava-hf's
        renders the same text), else the literal `USER: <image>\\n{question} ASSISTANT:`."""
        if getattr(self.processor, "chat_template", None):
            conversation = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": question}]}]
            return self.processor.apply_chat_template(conversation, add_generation_prompt=True, tokenize=False)
        return f"USER: {self.processor.image_token}\n{question} ASSISTANT:"

    def prompt_inputs(self, image: np.ndarray, question: str) -> dict[str, torch.Tensor]:
        """The processor's inputs (image tokens expanded, BOS added) on the model's device and dtype."""
        return self.on_model(self.processor(images=image, text=self.prompt(question), return_tensors="pt"))

    def answer(self, image: np.ndarray, instruction: str) -> tuple[str, torch.Tensor]:
        inputs = self.prompt_inputs(image, rewrite_prompt(instruction))
        tokenizer = self.processor.tokenizer
        sequence = self.model.generate(
            **inputs,
            do_sample=False,
            max_new_tokens=self.config.max_new_tokens,
            pad_token_id=tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id,
        )
        new_tokens = sequence[0, inputs["input_ids"].shape[1] :]
        text = tokenizer.decode(new_tokens, skip_special_tokens=True).strip()
        # One pass over prompt + answer gives the final layer's states for every token, image tokens included.
        with torch.no_grad():
            outputs = self.model(
                input_ids=sequence,
                attention_mask=torch.ones_like(sequence),
                pixel_values=inputs["pixel_values"],
                output_hidden_states=True,
            )
        return text, outputs.hidden_states[-1][0]

    def ground(self, answer: str, instruction: str) -> AugmentedInstruction:
        """The user's `instruction` with the answer's objects that it names (`refers_to`: every word of the name,
        up to case, articles and suffixes).

        The model may reword the instruction; its wording is dropped and only its boxes and directions are kept.
        Objects the instruction does not name (distractors, or names the model invented) are dropped; an answer
        grounding none of the instruction's objects is unusable.
        """
        parsed = AugmentedInstruction.from_text(answer)
        objects = [obj for obj in parsed.objects if refers_to(obj.name, instruction)]
        if not objects:
            raise InstructionFormatError(f"the answer grounds none of the objects of {instruction!r}: {answer!r}")
        return AugmentedInstruction(instruction, objects, parsed.robot_box)

    def alignment_modules(self) -> list[torch.nn.Module]:
        return [self.model.model.multi_modal_projector]

    def training_inputs(self, sample: TuningSample) -> dict[str, torch.Tensor]:
        """The prompt exactly as `answer` builds it (a rewrite sample is asked `rewrite_prompt` of its instruction),
        then the target's tokens and EOS, which alone are labelled."""
        question = rewrite_prompt(sample.grounded.instruction) if sample.kind == "rewrite" else sample.prompt
        inputs = self.prompt_inputs(sample.image, question)
        tokenizer = self.processor.tokenizer
        target = tokenizer(sample.target.strip(), add_special_tokens=False, return_tensors="pt")["input_ids"]
        eos = torch.tensor([[tokenizer.eos_token_id]])
        target = torch.cat([target, eos], dim=1).to(self.model.device)
        prompt_ids = inputs["input_ids"]
        inputs["input_ids"] = torch.cat([prompt_ids, target], dim=1)
        inputs["attention_mask"] = torch.ones_like(inputs["input_ids"])
        inputs["labels"] = torch.cat([torch.full_like(prompt_ids, -100), target], dim=1)
        return inputs
