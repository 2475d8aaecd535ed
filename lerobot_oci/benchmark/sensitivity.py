"""Do the positions in the text reach the action? The box sensitivity of a trained OCI checkpoint.

On frames of its own training data, the policy acts once on the augmented instructions it was trained with
and once with every box in them moved by `shift` in x and y (0.03 is 4 px of a 128 px frame, more than the
moved layout shifts an object). The figure is the mean change of the action over the spread of the actions
across those frames, both in the policy's normalised units: near 0 means the policy ignores where the text
says things are; as large as 1 means a box moves the action as much as a different frame does. With
`first_steps` the frames are drawn from the episodes' first steps only (`APPROACH_STEPS`: the approach, where
the arm still aims at the handle; 1: the first action, where the position matters most,
`examples/probe_position_information.py`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from lerobot.lerobot_types import TransitionKey
from lerobot.processor import TokenizerProcessorStep
from lerobot.processor.converters import create_transition
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from lerobot_oci.constants import OBS_GROUNDED_BOXES
from lerobot_oci.instruction import BOX_PATTERN, format_box, parse_box

if TYPE_CHECKING:
    from lerobot.datasets import LeRobotDataset
    from lerobot.policies.pretrained import PreTrainedPolicy
    from lerobot.processor import PolicyProcessorPipeline

APPROACH_STEPS = 10
"""The first steps of an episode, where the arm moves from its start towards the handle it has to reach."""


def box_offset(text: str, shift: float) -> tuple[float, float]:
    """The (dx, dy) that moves every box in the text by `shift` in x and in y, each axis towards whichever
    side keeps all of them inside the image (0 on an axis where neither does)."""
    boxes = [parse_box(match[0]) for match in BOX_PATTERN.finditer(text)]
    offsets = []
    for low, high in ((0, 2), (1, 3)):
        fits = [d for d in (shift, -shift) if all(b[low] + d >= 0 and b[high] + d <= 1 for b in boxes)]
        offsets.append(fits[0] if fits else 0.0)
    return offsets[0], offsets[1]


def shift_boxes(text: str, offset: tuple[float, float]) -> str:
    """The text with every box in it (the robot's included, so the directions stay true) moved by `offset`."""
    return BOX_PATTERN.sub(lambda m: format_box(_moved(parse_box(m[0]), *offset)), text)


def _moved(box, dx: float, dy: float):
    return (box[0] + dx, box[1] + dy, box[2] + dx, box[3] + dy)


def action_spread(actions):
    """The root mean square distance of the actions (frames x dimensions, a tensor or an array) from their mean:
    a box sensitivity's denominator, for a policy here and for the demonstrator in the position probe."""
    return ((actions - actions.mean(0)) ** 2).sum(-1).mean() ** 0.5


def frame_pool(frame_index: np.ndarray, first_steps: int | None = None) -> np.ndarray:
    """The dataset rows the frames are drawn from: all, or those of each episode's `first_steps` steps."""
    rows = np.arange(len(frame_index))
    return rows if first_steps is None else rows[frame_index < first_steps]


@dataclass(frozen=True)
class TrainedPolicy:
    """A checkpoint loaded once for any number of measurements: its policy and pipeline, the pipeline's
    tokenizer (to tokenize shifted texts) and the dataset it was trained on."""

    policy: PreTrainedPolicy
    preprocessor: PolicyProcessorPipeline
    tokenizer: TokenizerProcessorStep
    dataset: LeRobotDataset
    frame_index: np.ndarray


def carries_boxes(checkpoint: Path) -> bool:
    """Whether the checkpoint's instructions carry boxes: a box sensitivity is defined for it."""
    from lerobot.configs.policies import PreTrainedConfig

    config = PreTrainedConfig.from_pretrained(checkpoint)
    return bool(config.augment_instruction and config.use_absolute_position)


def load_trained_policy(checkpoint: Path) -> TrainedPolicy:
    """The checkpoint with its training data, whatever its instructions carry."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.pretrained_path = checkpoint
    train = TrainPipelineConfig.from_pretrained(checkpoint)
    dataset = LeRobotDataset(train.dataset.repo_id, root=train.dataset.root, episodes=train.dataset.episodes)
    policy = make_policy(config, ds_meta=dataset.meta)
    preprocessor, _ = make_pre_post_processors(config, pretrained_path=str(checkpoint))
    tokenizer = next(step for step in preprocessor.steps if isinstance(step, TokenizerProcessorStep))
    # One column on its own: through the dataset's transform every row's images would be decoded (97 s, not 0.3).
    frame_index = np.asarray(dataset.hf_dataset.select_columns(["frame_index"])["frame_index"])
    return TrainedPolicy(policy, preprocessor, tokenizer, dataset, frame_index)


def box_sensitivity(
    checkpoint: Path, frames: int = 64, shift: float = 0.03, seed: int = 0, first_steps: int | None = None
) -> dict | None:
    """The checkpoint's box sensitivity on `frames` frames of the dataset it was trained on, or of its
    episodes' first steps only (None for a policy whose instructions carry no boxes)."""
    if not carries_boxes(checkpoint):
        return None
    return measure_box_sensitivity(load_trained_policy(checkpoint), frames, shift, seed, first_steps)


def measure_box_sensitivity(
    trained: TrainedPolicy, frames: int = 64, shift: float = 0.03, seed: int = 0, first_steps: int | None = None
) -> dict:
    """`box_sensitivity` of a loaded checkpoint (load once, measure at several shifts and frame pools)."""
    policy, tokenizer, dataset = trained.policy, trained.tokenizer, trained.dataset
    pool = frame_pool(trained.frame_index, first_steps)
    picked = np.random.default_rng(seed).choice(pool, size=min(frames, len(pool)), replace=False)
    batch = trained.preprocessor(torch.utils.data.default_collate([dataset[int(i)] for i in picked]))
    offsets = [box_offset(text, shift) for text in batch["task"]]
    shifted_text = [shift_boxes(text, offset) for text, offset in zip(batch["task"], offsets, strict=True)]
    tokens = tokenizer(create_transition(observation={}, complementary_data={"task": shifted_text}))
    tokens = tokens[TransitionKey.OBSERVATION]
    shifted = {
        **batch,
        OBS_LANGUAGE_TOKENS: tokens[OBS_LANGUAGE_TOKENS],
        OBS_LANGUAGE_ATTENTION_MASK: tokens[OBS_LANGUAGE_ATTENTION_MASK],
    }
    if OBS_GROUNDED_BOXES in batch:  # box tokens: the same boxes as numbers move with the text
        slots = batch[OBS_GROUNDED_BOXES].clone()
        delta = torch.tensor([[dx, dy, dx, dy] for dx, dy in offsets], dtype=slots.dtype).unsqueeze(1)
        slots[..., 1:] += delta * slots[..., :1]  # valid slots only
        shifted[OBS_GROUNDED_BOXES] = slots
    policy.reset()
    actions = policy.predict_action_chunk(batch)[:, 0]
    policy.reset()
    moved_actions = policy.predict_action_chunk(shifted)[:, 0]
    spread = action_spread(actions)
    change = (moved_actions - actions).norm(dim=-1).mean()
    return {
        "box_sensitivity": float(change / spread),
        "shift": shift,
        "frames": len(picked),
        "first_steps": first_steps,
        "texts_changed": sum(a != b for a, b in zip(batch["task"], shifted_text, strict=True)),
    }
