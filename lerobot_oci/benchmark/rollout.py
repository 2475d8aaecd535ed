"""`lerobot-eval`'s rollout chain, one step at a time, for measurements on a checkpoint: env observation →
env and policy processors → `select_action` → processors → the env's action. The latency figures and the
failure probe (`examples/probe_rollout_failures.py`) drive it so that they see what an evaluation sees."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch


@dataclass
class EvalPipeline:
    policy: Any
    preprocessor: Any
    postprocessor: Any
    env_preprocessor: Any
    env_postprocessor: Any

    @classmethod
    def load(cls, checkpoint: Path, env_config) -> EvalPipeline:
        """The policy and its processors as `lerobot-eval --policy.path=checkpoint` builds them for `env_config`."""
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.envs.factory import make_env_pre_post_processors
        from lerobot.policies.factory import make_policy, make_pre_post_processors

        config = PreTrainedConfig.from_pretrained(checkpoint)
        config.pretrained_path = checkpoint
        policy = make_policy(config, env_cfg=env_config)
        preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path=str(checkpoint))
        return cls(policy, preprocessor, postprocessor, *make_env_pre_post_processors(env_config, config))

    def reset(self) -> None:
        """A new episode, as `lerobot-eval` starts one: it resets the policy only, and that reset also starts the
        OCI preprocessor's next episode (the rollout clock of `episodes.py`)."""
        self.policy.reset()

    def act(self, env, observation: dict) -> np.ndarray:
        """The action for `observation` of the vector env `env`, as `lerobot-eval` computes it."""
        from lerobot.envs.utils import preprocess_observation
        from lerobot.utils.constants import ACTION

        batch = preprocess_observation(observation)
        batch["task"] = list(env.call("task_description"))
        batch = self.preprocessor(self.env_preprocessor(batch))
        with torch.inference_mode():
            action = self.postprocessor(self.policy.select_action(batch))
        return self.env_postprocessor({ACTION: action})[ACTION].to("cpu").numpy()
