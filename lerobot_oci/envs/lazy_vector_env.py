"""`LazyVectorEnv`: a vector env built on first use, so that `lerobot-eval` holds one task's simulators at a time.

`lerobot-eval` makes every task's vector env before it evaluates the first (`make_env`), then runs and closes them
one after another. A Kitchen sub-env holds its own MuJoCo model and scenes (about 150 MB; the GL context they draw
through is shared, see `kitchen/offscreen.py`), so five tasks at a batch of 10 held 50 of them at once. LeRobot's
own multi-task suites defer the same way (`_LazyAsyncVectorEnv`), but that class builds only asynchronous envs,
with next-step autoreset; this one builds whatever it is given.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym


class LazyVectorEnv:
    """Stands for the vector env `make()` returns, and builds it the first time anything of it is used (a reset,
    a step, `call`, its spaces or sub-envs); `close()` frees it, and a later use builds it again."""

    def __init__(self, make: Callable[[], gym.vector.VectorEnv], num_envs: int):
        self._make = make
        self._env: gym.vector.VectorEnv | None = None
        self.num_envs = num_envs  # lerobot-eval sizes its batches from this before the first reset

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None

    def __getattr__(self, name: str) -> Any:
        # Only public names reach the env: a private one (lerobot-eval probes `_ensure` to prefetch the next task's
        # workers in a thread) must not build it, least of all in a thread the renderer's GL context is not on.
        if name.startswith("_"):
            raise AttributeError(name)
        if self._env is None:
            self._env = self._make()
        return getattr(self._env, name)
