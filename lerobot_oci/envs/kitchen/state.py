"""`KitchenSceneState`: what the env's `environment_state` vector carries, enough to re-project every box, and
the dataset side file that keeps each episode's first one (`meta/first_environment_states.json`).

Layout (version `STATE_LAYOUT_VERSION`): the full qpos (30), the kitchen's offset from its home position (3) and
the task's number in `TASK_NUMBERS` (1). It is privileged simulator state: the policy never reads it; only the
`sim` backend does, which is how the oracle's boxes reach the processors inside stock `lerobot-eval` (only
`pixels`, `agent_pos`, `environment_state` and `robot_state` of an observation get there).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

KITCHEN_QPOS_DIM = 30
ENV_STATE_DIM = KITCHEN_QPOS_DIM + 3 + 1
STATE_LAYOUT_VERSION = 1
TASK_NUMBERS = {"slide_cabinet": 0, "hinge_cabinet": 1, "light_switch": 2, "bottom_burner": 3, "microwave": 4}
"""Each task's number in a stored state: written out, not derived from the order of `TASKS`, so reordering or
adding tasks never changes what a recorded dataset's states mean. A new task takes the next free number."""
_TASK_BY_NUMBER = {number: name for name, number in TASK_NUMBERS.items()}
FIRST_ENVIRONMENT_STATES_FILE = "meta/first_environment_states.json"
"""Optional side file of a dataset: each episode's first-frame `environment_state` (what `sim` reads)."""


@dataclass(frozen=True)
class KitchenSceneState:
    qpos: np.ndarray
    kitchen_offset: np.ndarray
    task: str

    def to_vector(self) -> np.ndarray:
        return np.concatenate([self.qpos, self.kitchen_offset, [TASK_NUMBERS[self.task]]]).astype(np.float64)

    @classmethod
    def from_vector(cls, vector: np.ndarray) -> KitchenSceneState:
        """Read an `environment_state`, refusing one that is not the Kitchen's layout."""
        vector = np.asarray(vector, dtype=np.float64).reshape(-1)
        if vector.shape != (ENV_STATE_DIM,) or not np.all(np.isfinite(vector)):
            raise ValueError(
                f"a Kitchen environment_state has {ENV_STATE_DIM} finite numbers (qpos 30, kitchen offset 3, "
                f"task index 1); got shape {vector.shape}"
            )
        number = round(float(vector[-1]))
        if number not in _TASK_BY_NUMBER or abs(vector[-1] - number) > 1e-3:
            raise ValueError(f"environment_state names task number {vector[-1]}, not one of {sorted(_TASK_BY_NUMBER)}")
        qpos, offset = vector[:KITCHEN_QPOS_DIM], vector[KITCHEN_QPOS_DIM:-1]
        return cls(qpos=qpos, kitchen_offset=offset, task=_TASK_BY_NUMBER[number])


def write_first_environment_states(root: str | Path, states: dict[int, list[float]]) -> None:
    """Store each episode's first `environment_state` beside the dataset, with the layout's version."""
    record = {"layout_version": STATE_LAYOUT_VERSION, "states": {str(k): v for k, v in states.items()}}
    (Path(root) / FIRST_ENVIRONMENT_STATES_FILE).write_text(json.dumps(record))


def read_first_environment_states(root: str | Path) -> dict[int, np.ndarray]:
    """The side file's states by episode index; empty when the dataset has none (only `sim` needs them). A file
    without a version is the first layout's (datasets recorded before the version was written)."""
    path = Path(root) / FIRST_ENVIRONMENT_STATES_FILE
    if not path.exists():
        return {}
    record = json.loads(path.read_text())
    version = record.get("layout_version", 1)  # the first layout's files were the bare {episode: state} map
    if version != STATE_LAYOUT_VERSION:
        raise ValueError(
            f"{path} stores Kitchen states of layout version {version}; this lerobot-oci reads version "
            f"{STATE_LAYOUT_VERSION}: record the dataset again (lerobot-oci record-kitchen)"
        )
    states = record.get("states", record)
    return {int(k): np.asarray(v, dtype=np.float64) for k, v in states.items()}
