"""What the transformers-based backends share: lazy loading by Hub id or local folder, offloading, greedy
generation, and the final-layer embedding pooled to a fixed number of tokens.

A subclass says how to load its model and processor, how to ask it (`answer`), and how to read the answer
into an `AugmentedInstruction` (`ground`); everything else is here, so every backend offloads, reports its
weight size and builds its embedding the same way.
"""

from __future__ import annotations

import abc
import contextlib
import ctypes
import gc
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from lerobot_oci.instruction import AugmentedInstruction
from lerobot_oci.mllm.base import MLLMBackend, MLLMConfig, MLLMConfigurationError, pool_tokens
from lerobot_oci.mllm.tuning import TuningSample


class PretrainedBackend(MLLMBackend):
    """A vision-language model from transformers, loaded at the first frame that needs it."""

    default_model: str
    """The Hub repo id used when `--policy.mllm.model` is not given."""

    def __init__(self, config: MLLMConfig):
        super().__init__(config)
        self.model: Any = None
        self.processor: Any = None
        self._embedding_dim: int | None = None

    @property
    def model_ref(self) -> str:
        return self.config.model or self.default_model

    @property
    def embedding_dim(self) -> int:
        """Read from the model's config (not its weights), once."""
        if self._embedding_dim is None:
            from transformers import AutoConfig

            try:
                self._embedding_dim = self.hidden_size(AutoConfig.from_pretrained(self.model_ref))
            except (OSError, ValueError) as error:
                raise MLLMConfigurationError(
                    f"cannot read the '{self.name}' config {self.model_ref}: {error}"
                ) from None
        return self._embedding_dim

    @property
    def weight_bytes(self) -> int:
        """Bytes held by the loaded model's parameters and buffers (0 when offloaded): what
        `examples/benchmark_mllm.py` compares to show how much offloading frees."""
        if self.model is None:
            return 0
        tensors = [*self.model.parameters(), *self.model.buffers()]
        return sum(t.numel() * t.element_size() for t in tensors)

    def load_weights(self) -> None:
        if self.model is None:
            try:
                self.model, self.processor = self.load(self.model_ref)
            except (OSError, ValueError) as error:  # transformers' words for weights it cannot find or read
                raise MLLMConfigurationError(
                    f"cannot load the '{self.name}' weights {self.model_ref}: {error}"
                ) from None
            self.model.to(self.config.device).eval()

    def on_model(self, inputs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """A processor's outputs on the loaded model's device, the pixel values in its dtype."""
        moved = {key: value.to(self.model.device) for key, value in inputs.items()}
        moved["pixel_values"] = moved["pixel_values"].to(self.model.dtype)
        return moved

    def offload(self) -> None:
        """Drop the model; on glibc also hand the freed heap back to the system, which `free` alone keeps."""
        if self.model is None:
            return
        self.model = None
        gc.collect()
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
        _release_freed_heap()

    def augment(
        self, images: dict[str, np.ndarray], instruction: str, environment_state: np.ndarray | None = None
    ) -> AugmentedInstruction:
        _, image = self.camera_image(images)
        self.load_weights()
        with torch.inference_mode():
            answer, hidden = self.answer(image, instruction)
        grounded = self.ground(answer, instruction)
        grounded.embedding = pool_tokens(hidden, self.config.embedding_tokens)
        return grounded

    @abc.abstractmethod
    def load(self, model_ref: str) -> tuple[Any, Any]:
        """(model, processor) from a Hub repo id or a local folder written by `save_pretrained`."""

    @abc.abstractmethod
    def hidden_size(self, model_config: Any) -> int:
        """Width of the final layer whose states are the embedding."""

    @abc.abstractmethod
    def answer(self, image: np.ndarray, instruction: str) -> tuple[str, torch.Tensor]:
        """Greedy-decode the model's answer for one HWC uint8 image; with its final-layer states (T, D)."""

    @abc.abstractmethod
    def ground(self, answer: str, instruction: str) -> AugmentedInstruction:
        """Read the answer into the data model; `InstructionFormatError` when it cannot be read."""

    @abc.abstractmethod
    def alignment_modules(self) -> list[torch.nn.Module]:
        """The loaded model's vision-to-language alignment layers: all that projector-only tuning trains."""

    def freeze_all_but_alignment(self) -> list[torch.nn.Parameter]:
        """Freeze the loaded model except its alignment layers (the paper's tuning); the trainable parameters."""
        self.model.requires_grad_(False)
        for module in self.alignment_modules():
            module.requires_grad_(True)
        return [p for p in self.model.parameters() if p.requires_grad]

    lora_target_modules: tuple[str, ...] = ("q_proj", "v_proj")
    """Names (peft `target_modules`) of the language model's layers that LoRA adapts."""

    @abc.abstractmethod
    def training_inputs(self, sample: TuningSample) -> dict[str, torch.Tensor]:
        """One sample as the loaded model's inputs (batch of 1) with `labels`: the answer's tokens, -100
        elsewhere, so `model(**inputs).loss` is the answer's cross-entropy."""


def _release_freed_heap() -> None:
    with contextlib.suppress(OSError, AttributeError):  # not glibc: the allocator keeps what it keeps
        ctypes.CDLL(None).malloc_trim(0)
