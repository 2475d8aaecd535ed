"""`TuningSample`: one fine-tuning pair for a position-aware MLLM (paper: referring detection, then rewrites).

Backends turn a sample into their own model inputs (`PretrainedBackend.training_inputs`); the structured
answer (`grounded`) is kept beside the target text so that a backend whose native output is not text in the
paper's form (Florence-2's location tokens) can write its own target from the same boxes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_oci.instruction import AugmentedInstruction

SAMPLE_KINDS = ("referring", "rewrite")


@dataclass(frozen=True)
class TuningSample:
    """`referring`: prompt asks where one object is, target is its box, `grounded` holds that one object.
    `rewrite`: prompt carries the plain instruction, target is the augmented instruction, `grounded` its data."""

    kind: str
    image: np.ndarray
    prompt: str
    target: str
    grounded: AugmentedInstruction

    def __post_init__(self) -> None:
        if self.kind not in SAMPLE_KINDS:
            raise ValueError(f"a tuning sample is one of {SAMPLE_KINDS}, not {self.kind!r}")
        if self.image.ndim != 3 or self.image.shape[2] != 3 or self.image.dtype != np.uint8:
            raise ValueError(f"a tuning image is HWC uint8 RGB, got {self.image.shape} {self.image.dtype}")
