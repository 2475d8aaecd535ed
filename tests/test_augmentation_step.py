"""The instruction-augmentation step: one MLLM call per episode per environment, reused until the policy or
the preprocessor is reset; fallbacks that keep the rollout going; offload; training reads annotations only."""

from __future__ import annotations

import logging
from dataclasses import asdict

import numpy as np
import pytest
import torch
from lerobot.lerobot_types import TransitionKey
from lerobot.processor import create_transition
from lerobot.utils.constants import OBS_ENV_STATE

from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv
from lerobot_oci.episodes import start_rollout
from lerobot_oci.instruction import AugmentedInstruction, InstructionFormatError
from lerobot_oci.mllm import BACKENDS, MLLMConfig
from lerobot_oci.mllm.sim import SimulatorBackend
from lerobot_oci.processor_oci import InstructionAugmentationStep


@pytest.fixture(scope="module")
def frames():
    """Two environments' first frames (different tasks) and a later frame of each."""
    env = FrankaKitchenEnv(task="all", camera_views="left", image_size=32)
    try:
        firsts = [env.reset(seed=s, options={"task": t})[0] for s, t in ((0, "microwave"), (1, "light_switch"))]
        tasks = [env.tasks[i].instruction for i in (4, 2)]
        later = env.step(np.zeros(9))[0]
    finally:
        env.close()
    return firsts, later, tasks


def _transition(observations: list[dict], tasks: list[str]) -> dict:
    images = torch.stack([torch.as_tensor(o["pixels"]["left"]).permute(2, 0, 1).float() / 255 for o in observations])
    states = torch.stack([torch.as_tensor(o["environment_state"], dtype=torch.float32) for o in observations])
    observation = {"observation.images.left": images, OBS_ENV_STATE: states}
    return create_transition(observation=observation, complementary_data={"task": list(tasks)})


def _texts(transition: dict) -> list[str]:
    return transition[TransitionKey.COMPLEMENTARY_DATA]["task"]


def test_the_backend_answers_once_per_episode_per_environment(frames, caplog):
    firsts, later, tasks = frames
    step = InstructionAugmentationStep(mllm=asdict(MLLMConfig(backend="sim")))
    with caplog.at_level(logging.INFO, logger="lerobot_oci.processor_oci"):
        start_rollout()
        first_texts = _texts(step(_transition(firsts, tasks)))
        later_texts = _texts(step(_transition([later, later], tasks)))
        assert step.calls == 2
        assert later_texts == first_texts, "later frames reuse the first frame's answer"
        start_rollout()
        step(_transition([later, later], tasks))
        assert step.calls == 4, "a policy reset starts new episodes"
        step.reset()
        step(_transition(firsts, tasks))
        assert step.calls == 6, "so does a preprocessor reset (lerobot-rollout)"
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("OCI augment:")]
    assert len(lines) == 6 and first_texts[0] in lines[0] and first_texts[1] in lines[1]
    parsed = [AugmentedInstruction.from_text(t) for t in first_texts]
    assert [p.instruction for p in parsed] == tasks
    assert [o.name for p in parsed for o in p.objects] == ["microwave", "light switch"]


def test_a_new_task_in_one_row_asks_again_for_that_row_only(frames):
    firsts, _, tasks = frames
    step = InstructionAugmentationStep(mllm=asdict(MLLMConfig(backend="sim")))
    start_rollout()
    step(_transition(firsts, tasks))
    step(_transition(firsts, [tasks[0], tasks[0]]))
    assert step.calls == 3


class _Unparseable(SimulatorBackend):
    """A backend whose model answered with something the parser refuses."""

    def augment(self, images, instruction, environment_state=None):
        return AugmentedInstruction.from_text(
            f"{instruction}. The door is on the far side of the robotic arm [0,0,1,1]."
        )


def test_an_unusable_answer_falls_back_to_the_plain_instruction_and_is_counted(frames, caplog, monkeypatch):
    firsts, _, tasks = frames
    monkeypatch.setitem(BACKENDS, "unparseable", lambda: _Unparseable)
    step = InstructionAugmentationStep(mllm=asdict(MLLMConfig(backend="unparseable")))
    start_rollout()
    with caplog.at_level(logging.WARNING, logger="lerobot_oci.processor_oci"):
        texts = _texts(step(_transition(firsts, tasks)))
    assert texts == tasks and step.fallbacks == 2
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert "episode 1 (env 0)" in warnings[0] and "2 of 2 episodes fell back" in warnings[1]
    with pytest.raises(InstructionFormatError):
        _Unparseable(MLLMConfig()).augment({}, tasks[0])


def test_a_misconfigured_backend_fails_loudly_rather_than_falling_back(frames):
    firsts, _, tasks = frames
    transition = _transition(firsts, tasks)
    del transition[TransitionKey.OBSERVATION][OBS_ENV_STATE]
    start_rollout()
    with pytest.raises(ValueError, match="environment_state"):
        InstructionAugmentationStep(mllm=asdict(MLLMConfig(backend="sim")))(transition)


def test_offload_frees_the_backend_after_the_first_frame_and_reloads_next_episode(frames, monkeypatch):
    firsts, _, tasks = frames
    offloads = []  # the sim backend's weights are its own copy of the simulator: offloading closes it
    close = FrankaKitchenEnv.close
    monkeypatch.setattr(FrankaKitchenEnv, "close", lambda self: (offloads.append(1), close(self)))
    step = InstructionAugmentationStep(mllm=asdict(MLLMConfig(backend="sim", offload_after_episode_start=True)))
    start_rollout()
    first = _texts(step(_transition(firsts, tasks)))
    assert len(offloads) == 1, "the weights are freed once the episode's first frames are augmented"
    step(_transition(firsts, tasks))  # a later frame of the same episode asks nothing and frees nothing
    assert len(offloads) == 1
    start_rollout()
    assert _texts(step(_transition(firsts, tasks))) == first and step.calls == 4 and len(offloads) == 2


def test_training_batches_need_annotations_and_never_call_the_backend(frames):
    firsts, _, tasks = frames
    transition = _transition(firsts, tasks)
    transition[TransitionKey.COMPLEMENTARY_DATA]["episode_index"] = torch.tensor([0, 1])
    step = InstructionAugmentationStep(mllm=asdict(MLLMConfig(backend="sim")))
    with pytest.raises(ValueError, match="lerobot-oci annotate"):
        step(transition)
    assert step.calls == 0


def test_missing_or_empty_tasks_are_errors(frames):
    firsts, _, tasks = frames
    step = InstructionAugmentationStep(mllm=asdict(MLLMConfig(backend="sim")))
    with pytest.raises(ValueError, match="empty task"):
        step(_transition(firsts, [tasks[0], " "]))
    transition = _transition(firsts, tasks)
    del transition[TransitionKey.COMPLEMENTARY_DATA]["task"]
    with pytest.raises(ValueError, match="no 'task'"):
        step(transition)
