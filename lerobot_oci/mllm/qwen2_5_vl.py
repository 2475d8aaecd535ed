"""The `qwen2_5_vl` backend: Qwen2.5-VL rewrites the instruction from the episode's first frame.

It is asked with its chat template (one user turn: the image, then `rewrite_prompt`) and answers either in the
paper's text form (what the tuning sets teach it) or, untuned, in its native grounding JSON
(`[{"bbox_2d": [x1, y1, x2, y2], "label": ...}]`, absolute pixels of the image as the processor resized it).
Both are read into an `AugmentedInstruction` that keeps the user's words and only the objects they refer to.
"""

from __future__ import annotations

import json
import logging
import re
from typing import Any

import numpy as np
import torch
from PIL import Image

from lerobot_oci.instruction import ROBOT_NAME, AugmentedInstruction, Box, InstructionFormatError, refers_to
from lerobot_oci.mllm.base import MLLMConfig
from lerobot_oci.mllm.pretrained import PretrainedBackend
from lerobot_oci.mllm.prompts import rewrite_prompt
from lerobot_oci.mllm.tuning import TuningSample

logger = logging.getLogger(__name__)

_JSON_FENCE = re.compile(r"```(?:json)?\s*(?P<payload>.*?)```", flags=re.DOTALL)
_ROBOT_LABELS = {ROBOT_NAME, "robot arm", "robot"}


def _same_words(a: str, b: str) -> bool:
    return re.findall(r"[a-z0-9]+", a.lower()) == re.findall(r"[a-z0-9]+", b.lower())


class Qwen25VLBackend(PretrainedBackend):
    """Qwen2.5-VL through transformers' native classes (no remote code), in `mllm.dtype` (float32 by default)."""

    name = "qwen2_5_vl"
    default_model = "Qwen/Qwen2.5-VL-3B-Instruct"
    lora_target_modules = ("q_proj", "k_proj", "v_proj", "o_proj")
    """The language model's attention projections; the vision tower's attention is `qkv`/`proj`, so untouched."""

    def __init__(self, config: MLLMConfig):
        super().__init__(config)
        self.resized_size: tuple[int, int] | None = None
        """(width, height) in pixels of the last image as the processor resized it: the frame of JSON boxes."""

    def load(self, model_ref: str) -> tuple[Any, Any]:
        from transformers import Qwen2_5_VLForConditionalGeneration, Qwen2_5_VLProcessor

        model = Qwen2_5_VLForConditionalGeneration.from_pretrained(model_ref, dtype=self.config.torch_dtype)
        return model, Qwen2_5_VLProcessor.from_pretrained(model_ref)

    def hidden_size(self, model_config: Any) -> int:
        return model_config.text_config.hidden_size

    def alignment_modules(self) -> list[torch.nn.Module]:
        return [self.model.model.visual.merger]

    def prompt_inputs(self, image: np.ndarray, prompt: str) -> dict[str, torch.Tensor]:
        """The chat-templated user turn (image, then `prompt`) with the assistant's turn opened, as tensors.

        Also records the resized image size, `image_grid_thw` (t, h, w in patches) times the patch size.
        """
        messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompt}]}]
        text = self.processor.apply_chat_template(messages, add_generation_prompt=True, tokenize=False)
        inputs = self.processor(text=[text], images=[Image.fromarray(image)], return_tensors="pt")
        _, grid_h, grid_w = inputs["image_grid_thw"][0].tolist()
        patch = self.processor.image_processor.patch_size
        self.resized_size = (grid_w * patch, grid_h * patch)
        return {key: value.to(self.config.device) for key, value in inputs.items()}

    def answer(self, image: np.ndarray, instruction: str) -> tuple[str, torch.Tensor]:
        """Greedy answer, then one forward pass over prompt + answer for the final layer's states.

        `repetition_penalty=1.0` overrides the Hub generation config's 1.05: the paper's form repeats the
        robot's box in every sentence, and plain argmax is what `training_inputs` teaches.
        """
        inputs = self.prompt_inputs(image, rewrite_prompt(instruction))
        prompt_length = inputs["input_ids"].shape[1]
        sequences = self.model.generate(
            **inputs, do_sample=False, max_new_tokens=self.config.max_new_tokens, repetition_penalty=1.0
        )
        new_tokens = sequences[:, prompt_length:]
        text = self.processor.batch_decode(new_tokens, skip_special_tokens=True)[0].strip()
        full = dict(inputs)
        full["input_ids"] = sequences
        full["attention_mask"] = torch.ones_like(sequences)
        full["mm_token_type_ids"] = torch.cat([inputs["mm_token_type_ids"], torch.zeros_like(new_tokens)], dim=1)
        outputs = self.model(**full, output_hidden_states=True, use_cache=False, logits_to_keep=1)
        return text, outputs.hidden_states[-1][0]

    def training_inputs(self, sample: TuningSample) -> dict[str, torch.Tensor]:
        """The prompt exactly as `answer` builds it, then the target and the end-of-turn token as labels.

        The target is tokenized on its own, as generation continues from the prompt's last token.
        """
        inputs = self.prompt_inputs(sample.image, sample.prompt)
        tokenizer = self.processor.tokenizer
        target = tokenizer(sample.target + tokenizer.eos_token, add_special_tokens=False, return_tensors="pt")
        target_ids = target["input_ids"].to(self.config.device)
        inputs["input_ids"] = torch.cat([inputs["input_ids"], target_ids], dim=1)
        inputs["attention_mask"] = torch.ones_like(inputs["input_ids"])
        inputs["mm_token_type_ids"] = torch.cat([inputs["mm_token_type_ids"], torch.zeros_like(target_ids)], dim=1)
        inputs["labels"] = inputs["input_ids"].clone()
        inputs["labels"][:, : -target_ids.shape[1]] = -100
        return inputs

    def ground(self, answer: str, instruction: str) -> AugmentedInstruction:
        """Read the paper's text form or Qwen's grounding JSON; objects the instruction does not name are dropped.

        The user's instruction is always the one returned: when the model reworded it, its objects are kept
        with the user's words (and a warning is logged). A plain answer must repeat the instruction.
        """
        payload = self._json_payload(answer)
        if payload is not None:
            return self._ground_json(payload, instruction)
        parsed = AugmentedInstruction.from_text(answer)
        if not _same_words(parsed.instruction, instruction):
            if not parsed.objects:
                raise InstructionFormatError(f"the answer grounds nothing and is not the instruction: {answer!r}")
            logger.warning("qwen2_5_vl reworded %r as %r; keeping the user's words", instruction, parsed.instruction)
        objects = [obj for obj in parsed.objects if refers_to(obj.name, instruction)]
        return AugmentedInstruction(instruction, objects, parsed.robot_box)

    @staticmethod
    def _json_payload(answer: str) -> str | None:
        """The JSON of a fenced or bare grounding answer, or None for text."""
        fenced = _JSON_FENCE.search(answer)
        if fenced:
            return fenced["payload"]
        stripped = answer.strip()
        return stripped if stripped.startswith(("[", "{")) else None

    def _ground_json(self, payload: str, instruction: str) -> AugmentedInstruction:
        """Boxes in resized-image pixels -> normalised; the first box of each label wins."""
        if self.resized_size is None:
            raise InstructionFormatError("a grounding JSON answer needs the resized image size from `answer`")
        try:
            items = json.loads(payload)
        except json.JSONDecodeError as error:
            raise InstructionFormatError(f"unreadable grounding JSON ({error}): {payload!r}") from None
        items = [items] if isinstance(items, dict) else items
        if not isinstance(items, list):
            raise InstructionFormatError(f"grounding JSON is a list of boxes, got {payload!r}")
        robot_box: Box | None = None
        boxes: dict[str, Box] = {}
        for item in items:
            label, box = self._json_item(item)
            if label.lower() in _ROBOT_LABELS:
                robot_box = robot_box or box
            elif refers_to(label, instruction):
                boxes.setdefault(label, box)
        if robot_box is None:
            raise InstructionFormatError(f"grounding JSON without the {ROBOT_NAME}: {payload!r}")
        return AugmentedInstruction.from_boxes(instruction, boxes, robot_box)

    def _json_item(self, item: Any) -> tuple[str, Box]:
        if not (
            isinstance(item, dict) and isinstance(item.get("label"), str) and isinstance(item.get("bbox_2d"), list)
        ):
            raise InstructionFormatError(f"a grounding item is {{'bbox_2d': [x1, y1, x2, y2], 'label': ...}}: {item!r}")
        coords = item["bbox_2d"]
        if len(coords) != 4 or not all(isinstance(v, (int, float)) for v in coords):
            raise InstructionFormatError(f"bbox_2d has 4 numbers, got {coords!r}")
        width, height = self.resized_size
        box = tuple(round(v / size, 3) for v, size in zip(coords, (width, height, width, height), strict=True))
        return item["label"].strip(), box  # type: ignore[return-value]
