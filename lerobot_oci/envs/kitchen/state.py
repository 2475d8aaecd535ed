"""`KitchenSceneState`: what the env's `environment_state` vector carries, enough to re-project every box.

Layout: the full qpos (30), the kitchen's offset from its home position (3) and the task's index in `TASKS`
(1). It is privileged simulator state: the policy never reads it; only the `sim` backend does, which is how
the oracle's boxes reach the processors inside stock `lerobot-eval` (only `pixels`, `agent_pos`,
`environment_state` and `robot_state` of an observation get there).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_oci.envs.kitchen.tasks import TASKS

KITCHEN_QPOS_DIM = 30
ENV_STATE_DIM = KITCHEN_QPOS_DIM + 3 + 1
_TASK_NAMES = list(TASKS)


@dataclass(frozen=True)
class KitchenSceneState:
    qpos: np.ndarray
    kitchen_offset: np.ndarray
    task: str

    def to_vector(self) -> np.ndarray:
        return np.concatenate([self.qpos, self.kitchen_offset, [_TASK_NAMES.index(self.task)]]).astype(np.float64)

    @classmethod
    def from_vector(cls, vector: np.ndarray) -> KitchenSceneState:
        """Read an `environment_state`, refusing one that is not the Kitchen's layout."""
        vector = np.asarray(vector, dtype=np.float64).reshape(-1)
        if vector.shape != (ENV_STATE_DIM,) or not np.all(np.isfinite(vector)):
            raise ValueError(
                f"a Kitchen environment_state has {ENV_STATE_DIM} finite numbers (qpos 30, kitchen offset 3, "
                f"task index 1); got shape {vector.shape}"
            )
        index = round(float(vector[-1]))
        if not 0 <= index < len(_TASK_NAMES) or abs(vector[-1] - index) > 1e-3:
            raise ValueError(f"environment_state names task index {vector[-1]}, not one of 0..{len(_TASK_NAMES) - 1}")
        qpos, offset = vector[:KITCHEN_QPOS_DIM], vector[KITCHEN_QPOS_DIM:-1]
        return cls(qpos=qpos, kitchen_offset=offset, task=_TASK_NAMES[index])
