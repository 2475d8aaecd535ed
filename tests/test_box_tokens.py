"""Boxes as numbers beside the text (`box_tokens`, beyond the paper): the slots, the Fourier encoding, the
instruction step that fills them, and a policy whose action follows them."""

from __future__ import annotations

import math
from dataclasses import asdict

import numpy as np
import pytest
import torch
from conftest import raw_batch, tiny_config_kwargs
from lerobot.lerobot_types import TransitionKey
from lerobot.processor import create_transition
from lerobot.utils.constants import OBS_ENV_STATE

from lerobot_oci import AugmentedInstruction, OCIConfig, OCIPolicy, make_oci_pre_post_processors
from lerobot_oci.box_tokens import boxes_tensor, fourier_features
from lerobot_oci.constants import OBS_GROUNDED_BOXES
from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv
from lerobot_oci.episodes import start_rollout
from lerobot_oci.mllm import MLLMConfig
from lerobot_oci.processor_oci import InstructionAugmentationStep

ROBOT, CUBE = (0.3, 0.0, 0.7, 0.3), (0.1, 0.6, 0.2, 0.8)


def test_slots_hold_the_robot_then_each_object_and_zeros_elsewhere():
    slots = boxes_tensor(AugmentedInstruction.from_boxes("pick up the cube", {"cube": CUBE}, ROBOT), max_objects=2)
    expected = torch.tensor([[1, *ROBOT], [1, *CUBE], [0, 0, 0, 0, 0]], dtype=torch.float32)
    torch.testing.assert_close(slots, expected)
    assert not boxes_tensor(AugmentedInstruction.plain("pick up the cube"), max_objects=2).any()


def test_fourier_features_are_the_coordinate_then_sines_then_cosines_of_its_octaves():
    features = fourier_features(torch.tensor([[0.25, 0.5, 0.0, 1.0]]), n_frequencies=2)
    first = [features[0, i].item() for i in (0, 4, 5, 12, 13)]  # c, sin(pi c), sin(2 pi c), cos(pi c), cos(2 pi c)
    assert features.shape == (1, 4 * (1 + 2 * 2))
    assert first == pytest.approx([0.25, math.sin(math.pi / 4), 1.0, math.cos(math.pi / 4), 0.0], abs=1e-6)


def test_the_instruction_step_puts_the_answers_boxes_in_the_batch():
    env = FrankaKitchenEnv(task="microwave", camera_views="left", image_size=32)
    try:
        observation = env.reset(seed=0)[0]
        truth = env.object_boxes("left")
    finally:
        env.close()
    step = InstructionAugmentationStep(mllm=asdict(MLLMConfig(backend="sim")), box_slots=3)
    start_rollout()
    image = torch.as_tensor(observation["pixels"]["left"]).permute(2, 0, 1).float()[None] / 255
    state = torch.as_tensor(observation["environment_state"], dtype=torch.float32)[None]
    transition = create_transition(
        observation={"observation.images.left": image, OBS_ENV_STATE: state},
        complementary_data={"task": [env.task_description]},
    )
    slots = step(transition)[TransitionKey.OBSERVATION][OBS_GROUNDED_BOXES][0]
    robot, microwave = (np.asarray(truth[name]) for name in ("robotic arm", "microwave"))
    np.testing.assert_allclose(slots[0, 1:].numpy(), robot, atol=1e-3)  # boxes keep the text's 3 decimals
    np.testing.assert_allclose(slots[1, 1:].numpy(), microwave, atol=1e-3)
    assert slots[:, 0].tolist() == [1.0, 1.0, 0.0]


def test_a_policy_with_box_tokens_acts_on_the_numbers(tiny_t5):
    torch.manual_seed(0)
    kwargs = tiny_config_kwargs(tiny_t5)
    sim_boxes = {**kwargs, "augment_instruction": True, "mllm": MLLMConfig(backend="sim")}
    policy = OCIPolicy(OCIConfig(**sim_boxes, box_tokens=True))
    # The same images, state and tokens as the augmented step would give, from the plain pipeline's tokenizer.
    plain_preprocessor, _ = make_oci_pre_post_processors(OCIConfig(**kwargs))
    tokenised = plain_preprocessor(raw_batch(batch_size=1, tasks=["pick up the cube"]))
    here = boxes_tensor(AugmentedInstruction.from_boxes("pick up the cube", {"cube": CUBE}, ROBOT), 3)[None]
    moved = here.clone()
    moved[0, 1, 1:] += 0.02  # the cube 0.02 to the right and down, the text unchanged
    first = policy.predict_action_chunk({**tokenised, OBS_GROUNDED_BOXES: here})
    second = policy.predict_action_chunk({**tokenised, OBS_GROUNDED_BOXES: moved})
    assert not torch.allclose(first, second), "the box tokens reach the action"
    policy.train()
    loss, _ = policy.forward({**tokenised, OBS_GROUNDED_BOXES: here})
    loss.backward()
    assert policy.box_tokens.proj.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match=r"box_tokens=true needs .observation\.grounded_boxes."):
        policy.predict_action_chunk(tokenised)
