"""`make_oci_pre_post_processors` and the OCI processor steps.

Preprocessor: rename -> batch -> instruction augmentation (MLLM backend) -> tokenizer -> device ->
normalise. Postprocessor: unnormalise -> cpu. LeRobot's own rename, device and (un)normaliser steps stay,
because `lerobot-eval` and fine-tuning pass overrides for them by name.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import TransitionKey
from lerobot.processor import (
    ComplementaryDataProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    TokenizerProcessorStep,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import OBS_IMAGES
from transformers import AutoTokenizer

from lerobot_oci.configuration_oci import OCIConfig
from lerobot_oci.encoders import resolve_text_encoder
from lerobot_oci.instruction import InstructionFormatError
from lerobot_oci.mllm import MLLMBackend, MLLMConfig, make_backend


@dataclass
@ProcessorStepRegistry.register(name="oci_instruction_augmentation")
class InstructionAugmentationStep(ComplementaryDataProcessorStep):
    """Rewrites each sample's task string through the MLLM backend into the augmented instruction.

    With backend `none` (or `augment_instruction=false`) the user's words pass through unchanged, but a
    missing or empty task is still an error here rather than a silently meaningless text feature.
    """

    backend: str = "none"
    use_absolute_position: bool = True
    use_relative_position: bool = True
    task_key: str = "task"
    _backend: MLLMBackend = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._backend = make_backend(MLLMConfig(backend=self.backend))

    def complementary_data(self, complementary_data: dict[str, Any]) -> dict[str, Any]:
        tasks = complementary_data.get(self.task_key)
        if tasks is None:
            raise ValueError(
                f"the batch carries no '{self.task_key}' string: OCI is language-conditioned, so the dataset "
                "needs a task per episode (and the env a task_description)"
            )
        tasks = [tasks] if isinstance(tasks, str) else list(tasks)
        empty = [i for i, task in enumerate(tasks) if not isinstance(task, str) or not task.strip()]
        if empty:
            raise ValueError(f"empty task string for batch element(s) {empty}: OCI needs an instruction")
        images = self._frames(len(tasks)) if self._backend.needs_images else [{} for _ in tasks]
        try:
            augmented = [self._backend.augment(frame, task) for frame, task in zip(images, tasks, strict=True)]
        except InstructionFormatError as error:
            raise ValueError(f"the MLLM backend '{self.backend}' gave an invalid instruction: {error}") from error
        complementary_data[self.task_key] = [
            a.to_text(self.use_absolute_position, self.use_relative_position) for a in augmented
        ]
        return complementary_data

    def _frames(self, batch_size: int) -> list[dict[str, np.ndarray]]:
        """Each sample's camera images as HWC uint8 arrays keyed by camera name (what backends read)."""
        observation = self.transition.get(TransitionKey.OBSERVATION) or {}
        cameras = {
            key.removeprefix(f"{OBS_IMAGES}."): value
            for key, value in observation.items()
            if key.startswith(f"{OBS_IMAGES}.")
        }
        if not cameras:
            raise ValueError(f"the MLLM backend '{self.backend}' needs camera images, but the batch has none")
        as_uint8 = {
            name: (torch.as_tensor(value).detach().cpu().float().clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1)
            for name, value in cameras.items()
        }
        return [{name: images[i].numpy() for name, images in as_uint8.items()} for i in range(batch_size)]

    def get_config(self) -> dict[str, Any]:
        return {
            "backend": self.backend,
            "use_absolute_position": self.use_absolute_position,
            "use_relative_position": self.use_relative_position,
            "task_key": self.task_key,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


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
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The OCI pipelines: LeRobot's standard steps around the instruction and tokenizer steps."""
    steps = make_default_policy_processor_steps(config, dataset_stats)
    backend = config.mllm.backend if config.augment_instruction else "none"
    input_steps = [
        steps.rename_observations,
        steps.add_batch_dim,
        InstructionAugmentationStep(
            backend=backend,
            use_absolute_position=config.use_absolute_position,
            use_relative_position=config.use_relative_position,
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
