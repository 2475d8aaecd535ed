"""A tiny randomly-initialised LLaVA of the paper's structure with its processor, saved the real way, for the tests."""

from __future__ import annotations

from pathlib import Path

from random_llava import save_random_llava

from lerobot_oci.instruction import AugmentedInstruction

INSTRUCTION = "Pick up the polar bear to the blue box"
ROBOT = (0.052, 0.0, 0.552, 0.342)
GROUNDED = AugmentedInstruction.from_boxes(
    INSTRUCTION, {"polar bear": (0.396, 0.682, 0.516, 0.786), "blue box": (0.641, 0.302, 1.0, 0.646)}, ROBOT
)
# The answer as LLaVA decodes it after "ASSISTANT:" (the paper's augmented instruction), and a looser wording
# with a distractor and an "is at" box, as a model may write it.
PAPER_ANSWER = GROUNDED.to_text()
LOOSE_ANSWER = (
    "Pick up the polar bear [0.396, 0.682, 0.516, 0.786] to the blue box. The blue box is at [0.641, 0.302, 1.0, "
    "0.646]. The red cup is at [0.1, 0.7, 0.2, 0.9]. The polar bear is on the bottom of the robotic arm [0.052, "
    "0.000, 0.552, 0.342]. The blue box is to the right side of the robotic arm. The red cup is on the lower left "
    "of the robotic arm [0.052, 0.000, 0.552, 0.342]."
)
IMAGE_SIZE, PATCH = 32, 8


def save_tiny_llava(folder: Path) -> Path:
    """A 2+2-layer LLaVA of the paper's structure, with its processor and a tokenizer that knows the answers."""
    return save_random_llava(folder, IMAGE_SIZE, PATCH, extra_texts=(LOOSE_ANSWER,))
