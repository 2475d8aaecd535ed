"""Position-aware MLLM backends behind one interface, built by name from `MLLMConfig`.

Each factory imports its backend's module only when that backend is asked for, so choosing `none` or
`sim` never imports a vision-language model.
"""

from __future__ import annotations

from collections.abc import Callable

from lerobot_oci.mllm.base import MLLMBackend, MLLMConfig


def _none(config: MLLMConfig) -> MLLMBackend:
    from lerobot_oci.mllm.none import PlainInstructionBackend

    return PlainInstructionBackend(config)


def _sim(config: MLLMConfig) -> MLLMBackend:
    from lerobot_oci.mllm.sim import SimulatorBackend

    return SimulatorBackend(config)


def _florence2(config: MLLMConfig) -> MLLMBackend:
    from lerobot_oci.mllm.florence2 import Florence2Backend

    return Florence2Backend(config)


def _qwen2_5_vl(config: MLLMConfig) -> MLLMBackend:
    from lerobot_oci.mllm.qwen2_5_vl import Qwen25VLBackend

    return Qwen25VLBackend(config)


def _llava(config: MLLMConfig) -> MLLMBackend:
    from lerobot_oci.mllm.llava import LlavaBackend

    return LlavaBackend(config)


def _blip2(config: MLLMConfig) -> MLLMBackend:
    from lerobot_oci.mllm.blip2 import Blip2Backend

    return Blip2Backend(config)


def _tiny(config: MLLMConfig) -> MLLMBackend:
    from lerobot_oci.mllm.tiny.backend import TinyBackend

    return TinyBackend(config)


BACKENDS: dict[str, Callable[[MLLMConfig], MLLMBackend]] = {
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


def make_backend(config: MLLMConfig) -> MLLMBackend:
    """Build the backend `config.backend` names, or say which names exist."""
    try:
        factory = BACKENDS[config.backend]
    except KeyError:
        raise ValueError(f"unknown MLLM backend {config.backend!r}; available: {', '.join(sorted(BACKENDS))}") from None
    return factory(config)


__all__ = ["BACKENDS", "MLLMBackend", "MLLMConfig", "make_backend", "weights_identity"]
