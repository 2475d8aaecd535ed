"""The `tiny` backend: the project's own position-aware VLM (`lerobot-oci train-mllm`), which runs offline.

It is asked the same rewrite prompt as the other generative backends and answers the grounding as tokens (each
referred object's name, box and direction, then the robot's box); the backend writes the paper's augmented text
around the user's own words, so those are kept exactly. The embedding is the encoder's final-layer states over
image and prompt.
"""

from __future__ import annotations

import gc
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from lerobot_oci.instruction import AugmentedInstruction, GroundedObject
from lerobot_oci.mllm.base import MLLMBackend, MLLMConfig, pool_tokens
from lerobot_oci.mllm.prompts import rewrite_prompt


def resolve_checkpoint(reference: str) -> Path:
    """A local checkpoint folder as is, else a Hub repo id fetched into the Hugging Face cache."""
    path = Path(reference).expanduser()
    if path.is_dir():
        return path
    if path.exists() or reference.startswith((".", "/", "~")):
        raise FileNotFoundError(f"no tiny-MLLM checkpoint folder at {reference}")
    from huggingface_hub import snapshot_download

    return Path(snapshot_download(reference))


class TinyBackend(MLLMBackend):
    """Loads a `train-mllm` checkpoint (local folder or Hub id) at the first frame that needs it."""

    name = "tiny"

    def __init__(self, config: MLLMConfig):
        super().__init__(config)
        if not config.model:
            raise ValueError("the tiny backend needs --policy.mllm.model=<checkpoint folder or Hub id> (train-mllm)")
        self.model = None
        self.vocabulary = None
        self._width: int | None = None

    @property
    def embedding_dim(self) -> int:
        if self._width is None:
            self.load_weights()
            self._width = self.model.config.d_model
        return self._width

    def load_weights(self) -> None:
        if self.model is None:
            from lerobot_oci.mllm.tiny.training import load_tiny_vlm

            self.model, self.vocabulary = load_tiny_vlm(resolve_checkpoint(self.config.model))
            self.model.to(self.config.device).eval()

    def offload(self) -> None:
        self.model = None
        gc.collect()

    def augment(
        self, images: dict[str, np.ndarray], instruction: str, environment_state: np.ndarray | None = None
    ) -> AugmentedInstruction:
        _, image = self.camera_image(images)
        self.load_weights()
        size = self.model.config.image_size
        pixels = np.asarray(Image.fromarray(image).convert("RGB").resize((size, size), Image.BILINEAR))
        images_t = torch.as_tensor(pixels).permute(2, 0, 1)[None].float().div(255).to(self.config.device)
        prompt = torch.as_tensor([self.vocabulary.encode_prompt(rewrite_prompt(instruction))], device=images_t.device)
        with torch.inference_mode():
            ids, states = self.model.generate(images_t, prompt, torch.ones_like(prompt, dtype=torch.bool),
                                              self.config.max_new_tokens)  # fmt: skip
        objects, robot_box = self.vocabulary.decode_answer(ids[0].tolist(), "rewrite")
        grounded = [GroundedObject(name, box, direction) for name, box, direction in objects]
        embedding = pool_tokens(states[0], self.config.embedding_tokens)
        return AugmentedInstruction(instruction, grounded, robot_box, embedding)
