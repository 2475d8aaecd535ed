"""`make_oci_pre_post_processors` and the OCI processor steps.

Preprocessor: rename -> batch -> instruction augmentation (MLLM backend) -> tokenizer -> device ->
normalise. Postprocessor: unnormalise -> cpu. LeRobot's own rename, device and (un)normaliser steps stay,
because `lerobot-eval` and fine-tuning pass overrides for them by name.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.datasets import LeRobotDatasetMetadata
from lerobot.lerobot_types import TransitionKey
from lerobot.processor import (
    EnvTransition,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    TokenizerProcessorStep,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import OBS_ENV_STATE, OBS_IMAGES
from transformers import AutoTokenizer

from lerobot_oci.annotations import AnnotationStore, ensure_annotations
from lerobot_oci.box_tokens import boxes_tensor
from lerobot_oci.configuration_oci import OCIConfig
from lerobot_oci.constants import OBS_GROUNDED_BOXES, OBS_MLLM_EMBEDDING
from lerobot_oci.encoders import resolve_text_encoder
from lerobot_oci.episodes import current_rollout
from lerobot_oci.instruction import AugmentedInstruction
from lerobot_oci.mllm import MLLMConfig, make_backend, weights_identity
from lerobot_oci.mllm.answers import ask_backend
from lerobot_oci.mllm_override import take_mllm_override

logger = logging.getLogger(__name__)


@dataclass
@ProcessorStepRegistry.register(name="oci_instruction_augmentation")
class InstructionAugmentationStep(ProcessorStep):
    """Rewrites each sample's task into the augmented instruction, asking the MLLM once per episode.

    Rollouts (no `episode_index` in the batch): the backend answers at each environment's first frame and
    the answer is reused until the next episode, which starts when the policy is reset (the rollout clock,
    see `episodes.py`), when the preprocessor is reset, or when a row's task changes. Every call is logged at
    INFO as one `OCI augment:` line. An unusable answer (the rule is `mllm/answers.py`) falls back to the plain
    instruction with a warning naming the episode, the reason and the running count, and the rollout goes on.
    Built from a checkpoint whose policy got `--policy.mllm.*` flags, it runs the flags' MLLM and logs that
    (`mllm_override.py`); the backend and weights that run are logged once as an `OCI MLLM:` line.

    Training batches (they carry `episode_index`): the answers come from the dataset's annotations (see
    `annotations.py`), never from the backend. With backend `none` the user's words pass through unchanged.
    A missing or empty task is an error either way. Backends with an embedding add it to the observation
    as `observation.mllm_embedding` (zeros for a row that fell back).
    """

    mllm: dict[str, Any] = field(default_factory=dict)
    use_absolute_position: bool = True
    use_relative_position: bool = True
    task_key: str = "task"
    annotations_root: str | None = None
    box_slots: int = 0
    """With box tokens (`box_tokens=true`), the boxes also go into the batch as numbers, in this many slots."""
    calls: int = field(default=0, init=False)
    episodes: int = field(default=0, init=False)
    fallbacks: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        override = take_mllm_override()
        if override is not None and override != self.mllm:
            changed = {k: v for k, v in override.items() if self.mllm.get(k) != v}
            logger.warning("OCI MLLM: the --policy.mllm flags replace the checkpoint's MLLM settings: %s", changed)
            self.mllm = override
        self.mllm_config = MLLMConfig(**self.mllm)
        self._backend = make_backend(self.mllm_config)
        if self._backend.name != "none":
            logger.info(
                "OCI MLLM: backend '%s', weights %s%s", self._backend.name,
                self.mllm_config.model or "(the backend's default)",
                f" (digest {identity})" if (identity := weights_identity(self.mllm_config)) else "",
            )  # fmt: skip
        self._store: AnnotationStore | None = None
        self._rows: list[AugmentedInstruction | None] = []
        self._rollout_seen = current_rollout()

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        transition = transition.copy()
        complementary = dict(transition.get(TransitionKey.COMPLEMENTARY_DATA) or {})
        observation = dict(transition.get(TransitionKey.OBSERVATION) or {})
        tasks = self._tasks(complementary)
        if self._backend.name == "none":
            augmented = [AugmentedInstruction.plain(task) for task in tasks]
        elif "episode_index" in complementary:
            augmented = self._annotated(complementary["episode_index"], tasks)
        else:
            augmented = self._per_episode(observation, tasks)
        complementary[self.task_key] = [
            a.to_text(self.use_absolute_position, self.use_relative_position) for a in augmented
        ]
        if self.box_slots:
            observation[OBS_GROUNDED_BOXES] = torch.stack([boxes_tensor(a, self.box_slots - 1) for a in augmented])
        width = self._backend.embedding_dim
        if width is not None:
            observation[OBS_MLLM_EMBEDDING] = torch.stack(
                [_embedding_tensor(a.embedding, self.mllm_config.embedding_tokens, width) for a in augmented]
            )
        transition[TransitionKey.COMPLEMENTARY_DATA] = complementary
        transition[TransitionKey.OBSERVATION] = observation
        return transition

    def reset(self) -> None:
        """Forget the cached answers: every environment's next frame starts an episode."""
        self._rows = []

    def _tasks(self, complementary: dict[str, Any]) -> list[str]:
        tasks = complementary.get(self.task_key)
        if tasks is None:
            raise ValueError(
                f"the batch carries no '{self.task_key}' string: OCI is language-conditioned, so the dataset "
                "needs a task per episode (and the env a task_description)"
            )
        tasks = [tasks] if isinstance(tasks, str) else list(tasks)
        empty = [i for i, task in enumerate(tasks) if not isinstance(task, str) or not task.strip()]
        if empty:
            raise ValueError(f"empty task string for batch element(s) {empty}: OCI needs an instruction")
        return tasks

    def _annotated(self, episode_index: Any, tasks: list[str]) -> list[AugmentedInstruction]:
        if self.annotations_root is None:
            raise ValueError(
                "training batches read the MLLM's answers from the dataset's annotations, and this "
                "preprocessor was made without a dataset; run `lerobot-oci annotate --dataset.root=DIR "
                f"--mllm.backend={self.mllm_config.backend}` and train with lerobot-train"
            )
        if self._store is None:
            self._store = AnnotationStore.load(self.annotations_root, self.mllm_config)
        indices = [int(i) for i in torch.as_tensor(episode_index).reshape(-1)]
        return [self._store.get(i, task) for i, task in zip(indices, tasks, strict=True)]

    def _per_episode(self, observation: dict[str, Any], tasks: list[str]) -> list[AugmentedInstruction]:
        rollout = current_rollout()
        if rollout != self._rollout_seen:
            self._rows, self._rollout_seen = [], rollout
        if self._rows and len(self._rows) != len(tasks):
            logger.warning("OCI augment: batch size %d -> %d without a reset", len(self._rows), len(tasks))
            self._rows = []
        if not self._rows:
            self._rows = [None] * len(tasks)
        for row, (answer, task) in enumerate(zip(self._rows, tasks, strict=True)):
            if answer is not None and answer.instruction != task:
                logger.warning("OCI augment: env %d's task became %r without a reset; asking again", row, task)
                self._rows[row] = None
        new = [row for row, answer in enumerate(self._rows) if answer is None]
        if new:
            frames = self._frames(observation, len(tasks)) if self._backend.needs_images else [{} for _ in tasks]
            states = observation.get(OBS_ENV_STATE)
            for row in new:
                state = None if states is None else torch.as_tensor(states)[row].detach().cpu().double().numpy()
                self._rows[row] = self._ask(row, frames[row], tasks[row], state)
            if self.mllm_config.offload_after_episode_start:
                self._backend.offload()
        return list(self._rows)

    def _ask(self, row: int, frame: dict[str, np.ndarray], task: str, state: np.ndarray | None) -> AugmentedInstruction:
        self.episodes += 1
        self.calls += 1
        answer, error = ask_backend(self._backend, frame, task, state)
        if error is not None:
            self.fallbacks += 1
            logger.warning(
                "OCI augment fallback: episode %d (env %d): the '%s' answer was unusable (%s); using the plain "
                "instruction (%d of %d episodes fell back so far)",
                self.episodes, row, self._backend.name, error, self.fallbacks, self.episodes,
            )  # fmt: skip
        text = answer.to_text(self.use_absolute_position, self.use_relative_position)
        logger.info("OCI augment: episode %d (env %d): %s", self.episodes, row, text)
        return answer

    def _frames(self, observation: dict[str, Any], batch_size: int) -> list[dict[str, np.ndarray]]:
        """Each sample's camera images as HWC uint8 arrays keyed by camera name (what backends read)."""
        cameras = {
            key.removeprefix(f"{OBS_IMAGES}."): value
            for key, value in observation.items()
            if key.startswith(f"{OBS_IMAGES}.")
        }
        if not cameras:
            raise ValueError(f"the MLLM backend '{self._backend.name}' needs camera images, but the batch has none")
        as_uint8 = {
            name: (torch.as_tensor(value).detach().cpu().float().clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1)
            for name, value in cameras.items()
        }
        return [{name: images[i].numpy() for name, images in as_uint8.items()} for i in range(batch_size)]

    def get_config(self) -> dict[str, Any]:
        return {
            "mllm": dict(self.mllm),
            "use_absolute_position": self.use_absolute_position,
            "use_relative_position": self.use_relative_position,
            "task_key": self.task_key,
            "annotations_root": self.annotations_root,
            "box_slots": self.box_slots,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def _embedding_tensor(embedding: np.ndarray | None, n_tokens: int, width: int) -> torch.Tensor:
    """A row's (n_tokens, width) embedding; zeros for a plain fallback, which has none."""
    if embedding is None:
        return torch.zeros(n_tokens, width)
    return torch.as_tensor(embedding, dtype=torch.float32).reshape(n_tokens, width)


@dataclass
@ProcessorStepRegistry.register(name="oci_tokenizer")
class OCITokenizerStep(TokenizerProcessorStep):
    """LeRobot's tokenizer step, resolving `embedded:` text-encoder references to the PyPI-shipped files.

    The saved config keeps the reference, not this machine's site-packages path, so a checkpoint
    loads on any machine with the package installed.
    """

    def __post_init__(self) -> None:
        if self.tokenizer is None and self.tokenizer_name is not None:
            self.input_tokenizer = AutoTokenizer.from_pretrained(resolve_text_encoder(self.tokenizer_name))
        else:
            super().__post_init__()


def make_oci_pre_post_processors(
    config: OCIConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta: LeRobotDatasetMetadata | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The OCI pipelines: LeRobot's standard steps around the instruction and tokenizer steps.

    When a dataset is known (`dataset_meta`, or the one `lerobot-train` attached to the config through
    `make_policy`), its MLLM annotations are made first if missing, so `lerobot-train --policy.type=oci`
    never runs the MLLM per batch.
    """
    steps = make_default_policy_processor_steps(config, dataset_stats)
    mllm = config.mllm if config.augment_instruction else MLLMConfig(backend="none")
    dataset_meta = dataset_meta or getattr(config, "_runtime_dataset_meta", None)
    annotations_root = None
    if mllm.backend != "none" and dataset_meta is not None:
        ensure_annotations(dataset_meta.root, mllm)
        annotations_root = str(dataset_meta.root)
    input_steps = [
        steps.rename_observations,
        steps.add_batch_dim,
        InstructionAugmentationStep(
            mllm=asdict(mllm),
            annotations_root=annotations_root,
            use_absolute_position=config.use_absolute_position,
            use_relative_position=config.use_relative_position,
            box_slots=1 + config.max_grounded_objects if config.box_tokens else 0,
        ),
        OCITokenizerStep(
            tokenizer_name=config.text_encoder,
            max_length=config.tokenizer_max_length,
            padding="max_length",
            padding_side="right",
        ),
        steps.to_device,
        steps.normalize,
    ]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=[steps.unnormalize, steps.to_cpu])
