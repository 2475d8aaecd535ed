"""BLIP-2, the paper's non-position-aware comparison: an MLLM whose final-layer embedding reaches the policy
through feature reuse while the instruction stays as the user wrote it (BLIP-2 has no grounding output).

The backend runs transformers' native `Blip2ForConditionalGeneration` with its `Blip2Processor`, asks it
about the instruction's objects in BLIP-2's VQA form, and keeps the language model's final-layer states
over the query tokens, the question and the answer. Default `Salesforce/blip2-opt-2.7b`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from lerobot_oci.instruction import AugmentedInstruction
from lerobot_oci.mllm.pretrained import PretrainedBackend
from lerobot_oci.mllm.tuning import TuningSample


def blip2_question(instruction: str) -> str:
    return f"Question: which objects does the robot need to {instruction.rstrip('.')}? Answer:"


class Blip2Backend(PretrainedBackend):
    """BLIP-2 giving an embedding of the first frame and the instruction, and no boxes."""

    name = "blip2"
    default_model = "Salesforce/blip2-opt-2.7b"

    def load(self, model_ref: str) -> tuple[Any, Any]:
        from transformers import Blip2ForConditionalGeneration, Blip2Processor

        model = Blip2ForConditionalGeneration.from_pretrained(model_ref, dtype=self.config.torch_dtype)
        return model, Blip2Processor.from_pretrained(model_ref)

    def hidden_size(self, model_config: Any) -> int:
        return model_config.text_config.hidden_size

    def answer(self, image: np.ndarray, instruction: str) -> tuple[str, torch.Tensor]:
        inputs = self.on_model(self.processor(images=image, text=blip2_question(instruction), return_tensors="pt"))
        tokenizer = self.processor.tokenizer
        sequence = self.model.generate(
            **inputs,
            do_sample=False,
            max_new_tokens=self.config.max_new_tokens,
            pad_token_id=tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id,
        )
        prompt = inputs["input_ids"]
        if sequence.shape[1] < prompt.shape[1] or not torch.equal(sequence[:, : prompt.shape[1]], prompt):
            sequence = torch.cat([prompt, sequence], dim=1)  # a language model that returns only the new tokens
        text = tokenizer.decode(sequence[0, prompt.shape[1] :], skip_special_tokens=True).strip()
        with torch.no_grad():
            outputs = self.model(
                pixel_values=inputs["pixel_values"],
                input_ids=sequence,
                attention_mask=torch.ones_like(sequence),
                output_hidden_states=True,
            )
        return text, outputs.language_model_outputs.hidden_states[-1][0]

    def ground(self, answer: str, instruction: str) -> AugmentedInstruction:
        """The instruction unchanged: BLIP-2's answer names objects but has no positions to add."""
        return AugmentedInstruction(instruction)

    def alignment_modules(self) -> list[torch.nn.Module]:
        return [self.model.qformer, self.model.language_projection]

    def training_inputs(self, sample: TuningSample) -> dict[str, torch.Tensor]:
        raise ValueError(
            "the BLIP-2 variant uses BLIP-2 as released: it has no grounding to tune; fine-tune llava, qwen2_5_vl, "
            "florence2 or train the tiny model instead"
        )
