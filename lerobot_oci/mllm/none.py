"""The `none` backend: the plain instruction, as the paper's baseline policy sees it."""

from __future__ import annotations

import numpy as np

from lerobot_oci.instruction import AugmentedInstruction
from lerobot_oci.mllm.base import MLLMBackend


class PlainInstructionBackend(MLLMBackend):
    """Passes the instruction through; a policy using it needs no MLLM at run time."""

    name = "none"
    needs_images = False

    embedding_dim = None  # the plain instruction has no MLLM behind it

    def augment(
        self, images: dict[str, np.ndarray], instruction: str, environment_state: np.ndarray | None = None
    ) -> AugmentedInstruction:
        return AugmentedInstruction.plain(instruction)

    def offload(self) -> None:
        """There are no weights to free."""
