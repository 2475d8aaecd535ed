"""`--policy.mllm.*` flags given to `lerobot-eval` (or `lerobot-rollout`) with a checkpoint, handed to its
preprocessor.

Those scripts apply the flags to the policy's config but load the preprocessor from the checkpoint's own
processor files, whose instruction step holds the MLLM config the policy was trained with, so the flags would
change nothing. `OCIPolicy.from_pretrained` therefore leaves the flags' MLLM config here when it differs from
the checkpoint's, and the next instruction step built takes it, once, and says so in the log. One OCI policy
per process is the supported case, as for the rollout clock (`episodes.py`).
"""

from __future__ import annotations

from typing import Any

_offered: dict[str, Any] | None = None


def offer_mllm_override(mllm: dict[str, Any]) -> None:
    """The MLLM config the user's flags ask for, differing from the checkpoint's."""
    global _offered
    _offered = dict(mllm)


def take_mllm_override() -> dict[str, Any] | None:
    """The offered MLLM config, if any, and forget it (a later pipeline keeps its own)."""
    global _offered
    offered, _offered = _offered, None
    return offered
