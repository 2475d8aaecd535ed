"""A backend that fails in a different way at each episode, and `python tests/faulty_backend.py <lerobot-eval
flags>`: LeRobot's own `lerobot-eval` with that backend registered as `faulty` and every action the env gets,
and every embedding the policy reads, checked for non-finite values (counts written to `$FAULT_REPORT`)."""

from __future__ import annotations

import json
import os
import sys

import numpy as np
from conftest import TINY_MLLM_WIDTH

from lerobot_oci.instruction import AugmentedInstruction, InstructionFormatError
from lerobot_oci.mllm.base import MLLMBackend

WIDTH = TINY_MLLM_WIDTH
"""The embedded tiny MLLM's width, so a checkpoint trained with it reads this backend's good answers."""
ROBOT = (0.1, 0.5, 0.6, 1.0)


SWITCH = (0.2, 0.1, 0.3, 0.2)


def _answer(instruction: str, box=SWITCH, embedding: np.ndarray | None = None) -> AugmentedInstruction:
    answer = AugmentedInstruction.from_boxes(instruction, {"light switch": box}, ROBOT)
    answer.embedding = embedding
    return answer


def _good(instruction: str, tokens: int) -> AugmentedInstruction:
    return _answer(instruction, embedding=np.full((tokens, WIDTH), 0.5, dtype=np.float32))


def _raise(error: Exception):
    raise error


FAULTS = {
    "raises KeyError": lambda task, n: _raise(KeyError("logits")),
    "raises RuntimeError": lambda task, n: _raise(RuntimeError("CUDA out of memory")),
    "answer does not parse": lambda task, n: _raise(InstructionFormatError("no box for 'light switch'")),
    "returns None": lambda task, n: None,
    "rewords the instruction": lambda task, n: _good(f"please {task}", n),
    "zero-area box": lambda task, n: _answer(task, (0.2, 0.1, 0.2, 0.2), np.zeros((n, WIDTH), dtype=np.float32)),
    "NaN embedding": lambda task, n: _answer(task, embedding=np.full((n, WIDTH), np.nan, dtype=np.float32)),
    "wrong-shape embedding": lambda task, n: _answer(task, embedding=np.zeros((n + 1, WIDTH), dtype=np.float32)),
    "no embedding": lambda task, n: _answer(task),
}
"""Each way a backend can fail at an episode's first frame; all of them must become a counted fallback."""


class FaultyBackend(MLLMBackend):
    """Episode k fails in the k-th way of `FAULTS`; after the last, every episode gets a good answer."""

    name = "faulty"
    needs_images = False
    embedding_dim = WIDTH

    def __init__(self, config):
        super().__init__(config)
        self.asked = 0

    def augment(self, images, instruction, environment_state=None):
        faults = list(FAULTS.values())
        fault = faults[self.asked] if self.asked < len(faults) else lambda task, n: _good(task, n)
        self.asked += 1
        return fault(instruction, self.config.embedding_tokens)

    def offload(self) -> None:
        """Nothing to free."""


def _eval_with_checks(argv: list[str]) -> None:
    import torch
    from lerobot.scripts import lerobot_eval

    from lerobot_oci.constants import OBS_MLLM_EMBEDDING
    from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv
    from lerobot_oci.mllm import BACKENDS
    from lerobot_oci.modeling_oci import OCIPolicy

    BACKENDS["faulty"] = lambda: FaultyBackend
    seen = {"actions": 0, "non_finite_actions": 0, "embeddings": 0, "non_finite_embeddings": 0}
    step, select = FrankaKitchenEnv.step, OCIPolicy.select_action

    def checked_step(self, action):
        seen["actions"] += 1
        seen["non_finite_actions"] += int(not np.isfinite(action).all())
        return step(self, action)

    def checked_select(self, batch, **kwargs):
        seen["embeddings"] += 1
        seen["non_finite_embeddings"] += int(not torch.isfinite(batch[OBS_MLLM_EMBEDDING]).all())
        return select(self, batch, **kwargs)

    FrankaKitchenEnv.step, OCIPolicy.select_action = checked_step, checked_select
    sys.argv = ["lerobot-eval", *argv]
    try:
        lerobot_eval.main()
    finally:
        with open(os.environ["FAULT_REPORT"], "w") as stream:
            json.dump(seen, stream)


if __name__ == "__main__":
    _eval_with_checks(sys.argv[1:])
