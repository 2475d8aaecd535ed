"""The interface every position-aware MLLM backend implements, and the config that selects one."""

from __future__ import annotations

import abc
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from lerobot_oci.instruction import AugmentedInstruction

DEFAULT_BACKEND = "tiny"
"""The backend an unset `--policy.mllm.backend` means: the project's own position-aware VLM, shipped inside the
package, so the method runs offline with no flag."""


class MLLMConfigurationError(ValueError):
    """The backend cannot run as configured (weights that are not there, a camera the frame lacks, a simulator
    state the env does not send): every episode would fall back, so the run stops with this one line instead."""


def check_weights_folder(backend: str, reference: str) -> None:
    """Refuse, before any frame, a `--policy.mllm.model` that names a local folder that is not there (a Hub id is
    looked up when the weights load)."""
    path = Path(reference).expanduser()
    if not path.is_dir() and (path.exists() or reference.startswith((".", "/", "~"))):
        raise MLLMConfigurationError(
            f"--policy.mllm.model={reference}: there is no folder of '{backend}' weights there; give a checkpoint "
            "folder or a Hub repo id"
        )


@dataclass
class MLLMConfig:
    """Which backend rewrites the instruction (`--policy.mllm.backend=...`) and how it is run.

    Args:
        backend: None (unset) is the method's default where an instruction is augmented, the embedded
            `tiny` model (`resolve_backend`); `none` passes the user's instruction through unchanged (no
            embedding); `sim` reads the boxes from the simulator's scene state (no embedding; Kitchen only).
        model: Hub repo id or local folder of a learned backend's weights (None: the backend's default).
        camera: the camera the MLLM looks at, as named in `observation.images.<camera>` (None: the first name
            in alphabetical order, so annotation and rollout agree).
        embedding_tokens: the final-layer hidden states are pooled to this many tokens for feature reuse.
        max_new_tokens: generation budget of a learned backend's answer.
        device: where a learned backend runs.
        dtype: the weights' dtype (`float32`, `bfloat16`, `float16`); float32 by default because a checkpoint's
            own half precision is slow or unsupported on CPU.
        offload_after_episode_start: drop the backend's weights from memory once the episode's first frame
            is augmented; they are loaded again at the next episode's first frame.
    """

    backend: str | None = None
    model: str | None = None
    camera: str | None = None
    embedding_tokens: int = 8
    max_new_tokens: int = 160
    device: str = "cpu"
    dtype: str = "float32"
    offload_after_episode_start: bool = False

    def __post_init__(self) -> None:
        if self.embedding_tokens < 1:
            raise ValueError(f"embedding_tokens must be at least 1, got {self.embedding_tokens}")
        if self.dtype not in ("float32", "bfloat16", "float16"):
            raise ValueError(f"mllm.dtype is float32, bfloat16 or float16, not {self.dtype!r}")

    def resolve_backend(self, augments: bool) -> None:
        """Fill an unset backend: the embedded `tiny` model where the instruction is augmented, else `none`."""
        if self.backend is None:
            self.backend = DEFAULT_BACKEND if augments else "none"

    @property
    def torch_dtype(self) -> torch.dtype:
        return getattr(torch, self.dtype)

    def fingerprint(self) -> dict:
        """What decides a backend's answers: annotations made under another fingerprint are not reused."""
        answer = asdict(self)
        for runtime_only in ("device", "dtype", "offload_after_episode_start"):
            answer.pop(runtime_only)
        return answer


class MLLMBackend(abc.ABC):
    """Rewrites an instruction from the first frame of an episode.

    Backends know the instruction data model and nothing of the policy: they take the episode's first
    images (HWC uint8 arrays, keyed by camera name), the user's instruction and, where the env provides it,
    the simulator's `environment_state` at that frame (only the `sim` oracle reads it).
    """

    name: str
    needs_images: bool = True
    """False for backends that never look at the frame, so the preprocessor skips converting it."""

    def __init__(self, config: MLLMConfig):
        self.config = config
        if config.model is not None:  # a weights folder that is not there stops the run before any frame
            check_weights_folder(self.name, config.model)

    @property
    @abc.abstractmethod
    def embedding_dim(self) -> int | None:
        """Width of the final-layer embedding the backend returns, or None when it returns none. A backend
        without an embedding sets the class attribute `embedding_dim = None`, so `has_embedding` can tell from
        the class alone, before any weights load."""

    @abc.abstractmethod
    def augment(
        self, images: dict[str, np.ndarray], instruction: str, environment_state: np.ndarray | None = None
    ) -> AugmentedInstruction:
        """Ground the objects `instruction` refers to in `images`."""

    @abc.abstractmethod
    def offload(self) -> None:
        """Free the weights until the next `augment` loads them again."""

    def camera_image(self, images: dict[str, np.ndarray]) -> tuple[str, np.ndarray]:
        """The configured camera's image (or the alphabetically first camera's), with its name."""
        if not images:
            raise MLLMConfigurationError(f"the MLLM backend '{self.name}' needs a camera image, but the frame has none")
        camera = self.config.camera or min(images)
        if camera not in images:
            raise MLLMConfigurationError(
                f"--policy.mllm.camera={camera!r} is not among the frame's cameras {sorted(images)}"
            )
        return camera, images[camera]


def pool_tokens(hidden: torch.Tensor, n_tokens: int) -> np.ndarray:
    """(T, D) final-layer states -> (n_tokens, D) float32, averaging contiguous spans of the sequence."""
    if hidden.ndim != 2 or hidden.shape[0] == 0:
        raise ValueError(f"expected (tokens, width) hidden states, got shape {tuple(hidden.shape)}")
    pooled = torch.nn.functional.adaptive_avg_pool1d(hidden.float().T.unsqueeze(0), n_tokens)
    return pooled[0].T.contiguous().cpu().numpy()
