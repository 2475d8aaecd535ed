"""Position-aware MLLM backends behind one interface, built by name from `MLLMConfig`.

Each entry imports its backend's module only when that backend is asked for, so choosing `none` or
`sim` never imports a vision-language model.
"""

from __future__ import annotations

from collections.abc import Callable

from lerobot_oci.mllm.base import MLLMBackend, MLLMConfig


def _none() -> type[MLLMBackend]:
    from lerobot_oci.mllm.none import PlainInstructionBackend

    return PlainInstructionBackend


def _sim() -> type[MLLMBackend]:
    # The one backend that knows an environment: the oracle reads the Kitchen simulator's own scene state.
    from lerobot_oci.mllm.sim import SimulatorBackend

    return SimulatorBackend


def _florence2() -> type[MLLMBackend]:
    from lerobot_oci.mllm.florence2 import Florence2Backend

    return Florence2Backend


def _qwen2_5_vl() -> type[MLLMBackend]:
    from lerobot_oci.mllm.qwen2_5_vl import Qwen25VLBackend

    return Qwen25VLBackend


def _llava() -> type[MLLMBackend]:
    from lerobot_oci.mllm.llava import LlavaBackend

    return LlavaBackend


def _blip2() -> type[MLLMBackend]:
    from lerobot_oci.mllm.blip2 import Blip2Backend

    return Blip2Backend


def _tiny() -> type[MLLMBackend]:
    from lerobot_oci.mllm.tiny.backend import TinyBackend

    return TinyBackend


BACKENDS: dict[str, Callable[[], type[MLLMBackend]]] = {
    "none": _none,
    "sim": _sim,
    "florence2": _florence2,
    "qwen2_5_vl": _qwen2_5_vl,
    "llava": _llava,
    "blip2": _blip2,
    "tiny": _tiny,
}


def _tiny_weights(config: MLLMConfig) -> str:
    from lerobot_oci.mllm.tiny.backend import weights_digest

    return weights_digest(config.model)


WEIGHTS_IDENTITIES: dict[str, Callable[[MLLMConfig], str]] = {"tiny": _tiny_weights}
"""Backends whose config does not pin their weights: a `tiny` folder, or the shipped checkpoint, changes with a
retrain or a package update while `--mllm.model` stays the same."""


def weights_identity(config: MLLMConfig) -> str | None:
    """A digest of the weights `config` loads where the config alone does not pin them, else None; annotations
    made by other weights are not reused."""
    identity = WEIGHTS_IDENTITIES.get(config.backend)
    return identity(config) if identity else None


def backend_class(name: str) -> type[MLLMBackend]:
    """The class of the backend called `name`, or say which names exist."""
    try:
        entry = BACKENDS[name]
    except KeyError:
        raise ValueError(f"unknown MLLM backend {name!r}; available: {', '.join(sorted(BACKENDS))}") from None
    return entry()


def has_embedding(name: str) -> bool:
    """Whether the backend answers with a final-layer embedding (what feature reuse needs), known from its class
    without loading weights."""
    return backend_class(name).embedding_dim is not None


def make_backend(config: MLLMConfig) -> MLLMBackend:
    """Build the backend `config.backend` names, or say which names exist."""
    return backend_class(config.backend)(config)


__all__ = [
    "BACKENDS",
    "MLLMBackend",
    "MLLMConfig",
    "backend_class",
    "has_embedding",
    "make_backend",
    "weights_identity",
]
