"""The interface every position-aware MLLM backend implements, and the config that selects one."""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from lerobot_oci.instruction import AugmentedInstruction


@dataclass
class MLLMConfig:
    """Which backend rewrites the instruction (`--policy.mllm.backend=...`) and how it is run.

    `none` passes the user's instruction through unchanged and yields no embedding.
    """

    backend: str = "none"
    offload_after_episode_start: bool = False


class MLLMBackend(abc.ABC):
    """Rewrites an instruction from the first frame of an episode.

    Backends know the instruction data model and nothing of the policy: they take the episode's first
    images (HWC uint8 arrays, keyed by camera name) and the user's instruction.
    """

    name: str
    needs_images: bool = True
    """False for backends that never look at the frame, so the preprocessor skips converting it."""

    @property
    @abc.abstractmethod
    def embedding_dim(self) -> int | None:
        """Width of the final-layer embedding the backend returns, or None when it returns none."""

    @abc.abstractmethod
    def augment(self, images: dict[str, np.ndarray], instruction: str) -> AugmentedInstruction:
        """Ground the objects `instruction` refers to in `images`."""
