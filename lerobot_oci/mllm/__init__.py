"""Position-aware MLLM backends behind one interface, built by name from `MLLMConfig`."""

from __future__ import annotations

from collections.abc import Callable

from lerobot_oci.mllm.base import MLLMBackend, MLLMConfig
from lerobot_oci.mllm.none import PlainInstructionBackend

BACKENDS: dict[str, Callable[[MLLMConfig], MLLMBackend]] = {
    "none": lambda cfg: PlainInstructionBackend(),
}


def make_backend(config: MLLMConfig) -> MLLMBackend:
    """Build the backend `config.backend` names, or say which names exist."""
    try:
        factory = BACKENDS[config.backend]
    except KeyError:
        raise ValueError(f"unknown MLLM backend {config.backend!r}; available: {', '.join(sorted(BACKENDS))}") from None
    return factory(config)


__all__ = ["BACKENDS", "MLLMBackend", "MLLMConfig", "make_backend"]
