"""The rollout clock: how the preprocessor learns that a new episode started inside stock `lerobot-eval`.

`lerobot-eval` calls `policy.reset()` before every rollout (all sub-envs reset together; LeRobot freezes the
sub-envs that finish early) but never `preprocessor.reset()`. `OCIPolicy.reset()` therefore ticks this
process-wide clock, and the instruction-augmentation step treats a tick as "every row starts a new episode".
One OCI policy per process is the supported case: interleaving the rollouts of two in one process would
make each one's reset restart the other's episodes.
"""

from __future__ import annotations

_rollout = 0


def start_rollout() -> None:
    """Mark that the policy was reset: the next frame of every environment is an episode's first."""
    global _rollout
    _rollout += 1


def current_rollout() -> int:
    return _rollout
