"""The `tiny` backend: the project's own position-aware VLM (`lerobot-oci train-mllm`), which runs offline.

It is asked the same rewrite prompt as the other generative backends and answers the grounding as tokens (each
referred object's name, box and direction, then the robot's box); the backend writes the paper's augmented text
around the user's own words, so those are kept exactly. The embedding is the encoder's final-layer states over
image and prompt.
"""

from __future__ import annotations

import gc
import hashlib
from collections.abc import Callable
from importlib.resources import files
from pathlib import Path

import numpy as np
from PIL import Image

from lerobot_oci.instruction import AugmentedInstruction, GroundedObject
from lerobot_oci.mllm.base import MLLMBackend, MLLMConfig, MLLMConfigurationError, check_weights_folder, pool_tokens
from lerobot_oci.mllm.prompts import rewrite_prompt
from lerobot_oci.mllm.tiny.inference import WEIGHTS_FILE, load_tiny_config, load_tiny_vlm, predict

EMBEDDED_CHECKPOINT = "embedded"
"""`--policy.mllm.model=embedded` (the default): the checkpoint `train-mllm` made that ships inside the package."""


def resolve_checkpoint(reference: str) -> Path:
    """The shipped checkpoint, a local checkpoint folder as is, else a Hub repo id fetched into the HF cache."""
    if reference == EMBEDDED_CHECKPOINT:
        return Path(str(files("lerobot_oci.mllm.tiny").joinpath("checkpoint")))
    check_weights_folder("tiny", reference)
    path = Path(reference).expanduser()
    if path.is_dir():
        return path
    from huggingface_hub import snapshot_download

    try:
        return Path(snapshot_download(reference))
    except Exception as error:  # the Hub client's errors for an unknown id, no network or an empty cache
        raise MLLMConfigurationError(
            f"--policy.mllm.model={reference}: no tiny-MLLM checkpoint by that Hub id ({type(error).__name__})"
        ) from None


def weights_digest(reference: str | None) -> str:
    """The first 16 hex digits of the sha256 of the checkpoint's weights: what tells a retrained checkpoint, or a
    newer shipped one, from the weights an annotation was made with."""
    weights = resolve_checkpoint(reference or EMBEDDED_CHECKPOINT) / WEIGHTS_FILE
    if not weights.is_file():
        raise MLLMConfigurationError(f"{weights} is missing: not a saved tiny VLM")
    return hashlib.sha256(weights.read_bytes()).hexdigest()[:16]


class TinyBackend(MLLMBackend):
    """Loads a `train-mllm` checkpoint (the shipped one, a local folder or a Hub id) at the first frame that needs
    it; it runs on the CPU (a few million parameters, once per episode), whatever `mllm.device` says."""

    name = "tiny"

    def __init__(self, config: MLLMConfig):
        super().__init__(config)
        self.reference = config.model or EMBEDDED_CHECKPOINT
        self.model = None
        self.vocabulary = None
        self._width: int | None = None

    @property
    def embedding_dim(self) -> int:
        """Read from the checkpoint's config.json, without loading its weights."""
        if self._width is None:
            self._width = self._loaded(load_tiny_config).d_model
        return self._width

    def load_weights(self) -> None:
        if self.model is None:
            self.model, self.vocabulary = self._loaded(load_tiny_vlm)
            self.model.eval()

    def _loaded[T](self, load: Callable[[Path], T]) -> T:
        """`load(checkpoint folder)`, a folder that holds no (or a broken) checkpoint said in one line."""
        folder = resolve_checkpoint(self.reference)
        try:
            return load(folder)
        except (OSError, ValueError) as error:
            raise MLLMConfigurationError(f"cannot load the tiny MLLM from {self.reference}: {error}") from None

    def offload(self) -> None:
        self.model = None
        gc.collect()

    def augment(
        self, images: dict[str, np.ndarray], instruction: str, environment_state: np.ndarray | None = None
    ) -> AugmentedInstruction:
        _, image = self.camera_image(images)
        self.load_weights()
        size = self.model.config.image_size
        if image.shape[:2] != (size, size):
            image = np.asarray(Image.fromarray(image).convert("RGB").resize((size, size), Image.BILINEAR))
        ids, states = predict(self.model, self.vocabulary, [image], [rewrite_prompt(instruction)], ["rewrite"])
        objects, robot_box = self.vocabulary.decode_answer(ids[0].tolist(), "rewrite")
        grounded = [GroundedObject(name, box, direction) for name, box, direction in objects]
        embedding = pool_tokens(states[0], self.config.embedding_tokens)
        return AugmentedInstruction(instruction, grounded, robot_box, embedding)
