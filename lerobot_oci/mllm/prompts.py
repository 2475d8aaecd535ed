"""The prompts the generative backends are asked with, and that their tuning data is written in.

One wording for the backends and the tuning sets (`tuning_data.py`), so a model fine-tuned on those sets is
asked exactly what it learned to answer.
"""

from __future__ import annotations

from lerobot_oci.instruction import ROBOT_NAME

REWRITE_PROMPT = (
    "Rewrite the robot instruction for this image. Keep the instruction's words; after each object it refers "
    "to, add the object's box [xmin, ymin, xmax, ymax] normalised to the image with three decimals; leave out "
    f"objects it does not refer to. Then, for each referred object, add one sentence 'The <object> is on the "
    f"<direction> of the {ROBOT_NAME} [box].' with direction one of left, right, top, bottom, upper-left, "
    "upper-right, bottom-left, bottom-right. Instruction: {instruction}"
)
REFERRING_PROMPT = "Where is the {name} in the image? Answer with its box [xmin, ymin, xmax, ymax]."


def rewrite_prompt(instruction: str) -> str:
    return REWRITE_PROMPT.format(instruction=instruction.strip())


def referring_prompt(name: str) -> str:
    return REFERRING_PROMPT.format(name=name.strip())
