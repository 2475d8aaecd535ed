"""One rule for MLLM answers: whatever a backend does wrong at an episode's first frame is the plain instruction
with a one-line reason, counted once per episode, in rollouts and in annotation alike; only a misconfiguration
stops the run; nothing non-finite reaches the batch."""

from __future__ import annotations

import shutil
from dataclasses import asdict

import numpy as np
import pytest
import torch
from faulty_backend import FAULTS, WIDTH, FaultyBackend, _good
from lerobot.lerobot_types import TransitionKey
from lerobot.processor import create_transition

from lerobot_oci.annotations import AnnotationStore, annotate_dataset
from lerobot_oci.constants import OBS_MLLM_EMBEDDING
from lerobot_oci.episodes import start_rollout
from lerobot_oci.instruction import AugmentedInstruction
from lerobot_oci.mllm import BACKENDS, MLLMConfig
from lerobot_oci.mllm.answers import ask_backend
from lerobot_oci.mllm.base import MLLMConfigurationError
from lerobot_oci.processor_oci import InstructionAugmentationStep

TASK = "turn the light switch on"
FAULTY = MLLMConfig(backend="faulty")


def _failing_in(way: str) -> FaultyBackend:
    backend = FaultyBackend(FAULTY)
    backend.asked = list(FAULTS).index(way)
    return backend


@pytest.mark.parametrize("way", list(FAULTS))
def test_every_way_an_answer_can_fail_is_the_plain_instruction_with_a_one_line_reason(way):
    answer, reason = ask_backend(_failing_in(way), {}, TASK, None)
    assert answer.instruction == TASK and answer.objects == [] and answer.robot_box is None
    assert answer.embedding is None, "a fallback carries no embedding of the bad answer's"
    assert reason and "\n" not in reason


def test_a_good_answer_passes_unchanged():
    backend = FaultyBackend(FAULTY)
    backend.asked = len(FAULTS)
    answer, reason = ask_backend(backend, {}, TASK, None)
    assert reason is None and answer.objects[0].name == "light switch" and answer.embedding.shape == (8, WIDTH)


@pytest.mark.parametrize(
    ("way", "words"),
    [
        ("raises KeyError", "KeyError"),
        ("returns None", "NoneType"),
        ("rewords the instruction", "rewords"),
        ("zero-area box", "zero area"),
        ("NaN embedding", "non-finite"),
        ("wrong-shape embedding", "shape (9, 192), expected (8, 192)"),
        ("no embedding", "no embedding"),
    ],
)
def test_the_reason_names_what_was_wrong(way, words):
    assert words in ask_backend(_failing_in(way), {}, TASK, None)[1]


def test_a_misconfiguration_stops_the_run_and_an_interrupt_is_not_swallowed():
    class Misconfigured(FaultyBackend):
        def augment(self, images, instruction, environment_state=None):
            raise MLLMConfigurationError("--policy.mllm.camera='top' is not among the frame's cameras ['left']")

    class Interrupted(FaultyBackend):
        def augment(self, images, instruction, environment_state=None):
            raise KeyboardInterrupt

    with pytest.raises(MLLMConfigurationError, match="camera"):
        ask_backend(Misconfigured(FAULTY), {}, TASK, None)
    with pytest.raises(KeyboardInterrupt):
        ask_backend(Interrupted(FAULTY), {}, TASK, None)


def test_a_backend_without_an_embedding_never_has_one_read():
    class BoxesOnly(FaultyBackend):
        embedding_dim = None

    backend = BoxesOnly(FAULTY)
    backend.asked = list(FAULTS).index("NaN embedding")
    answer, reason = ask_backend(backend, {}, TASK, None)
    assert reason is None and answer.objects, "the boxes are good; the embedding is never read"


def _transition(tasks: list[str]):
    observation = {"observation.state": torch.zeros(len(tasks), 9)}
    return create_transition(observation=observation, complementary_data={"task": tasks})


def test_a_rollout_counts_each_fallback_once_per_episode_and_sends_only_finite_embeddings(monkeypatch):
    monkeypatch.setitem(BACKENDS, "faulty", lambda: FaultyBackend)
    step = InstructionAugmentationStep(mllm=asdict(FAULTY))
    tasks = [TASK, "open the microwave door"]
    episodes = 0
    while episodes < len(FAULTS) + 1:  # every fault, then good answers
        start_rollout()
        for _ in range(3):  # three frames per episode: only the first asks
            observation = step(_transition(tasks))[TransitionKey.OBSERVATION]
            assert torch.isfinite(observation[OBS_MLLM_EMBEDDING]).all()
        episodes += len(tasks)
    assert step.calls == step.episodes == episodes == 10
    assert step.fallbacks == len(FAULTS)


def test_annotation_follows_the_same_rule(kitchen_demos, tmp_path):
    demos = tmp_path / "demos"
    shutil.copytree(kitchen_demos, demos)
    backend = FaultyBackend(FAULTY)
    backend.asked = len(FAULTS) - 3  # the last three faults, then a good answer
    report = annotate_dataset(demos, FAULTY, backend=backend)
    assert report.episodes == 4 and report.fallbacks == 3
    store = AnnotationStore.load(demos, FAULTY)
    fell_back = [e for e, record in store.records.items() if record["fallback"]]
    assert fell_back == [0, 1, 2] and all(store.records[e]["error"] for e in fell_back)
    good = store.records[3]
    answer = store.get(3, good["instruction"])
    expected = _good(good["instruction"], FAULTY.embedding_tokens)
    assert answer.objects == expected.objects and np.array_equal(answer.embedding, expected.embedding)
    assert isinstance(store.get(0, store.records[0]["instruction"]), AugmentedInstruction)
