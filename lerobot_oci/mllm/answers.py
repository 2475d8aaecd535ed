"""One rule for what a backend answers at an episode's first frame, in rollouts and in dataset annotation alike.

An answer is used only if it keeps the user's instruction word for word, every box is a normalised box of
non-zero area, and (for a backend with an embedding) the embedding has the configured shape and only finite
values. Anything else the backend does at run time (raising any exception, returning nothing or something
else, an answer that does not parse) becomes the plain instruction, with the reason, for the caller to log and
count; so one bad frame never ends an evaluation and nothing non-finite reaches the policy. A misconfiguration
(`MLLMConfigurationError`: weights that are not there, a camera the frame lacks) is not a fallback: it raises,
since every episode would fall back.
"""

from __future__ import annotations

import numpy as np

from lerobot_oci.instruction import ROBOT_NAME, AugmentedInstruction, InstructionFormatError, validate_box
from lerobot_oci.mllm.base import MLLMBackend, MLLMConfigurationError


def ask_backend(
    backend: MLLMBackend, images: dict[str, np.ndarray], task: str, environment_state: np.ndarray | None
) -> tuple[AugmentedInstruction, str | None]:
    """The backend's answer for one first frame, or the plain instruction and, in one line, why."""
    try:
        answer = backend.augment(images, task, environment_state)
    except MLLMConfigurationError:
        raise
    except Exception as error:
        return AugmentedInstruction.plain(task), " ".join(f"{type(error).__name__}: {error}".split())
    problem = answer_problem(answer, task, backend.embedding_dim, backend.config.embedding_tokens)
    return (AugmentedInstruction.plain(task), problem) if problem else (answer, None)


def answer_problem(answer: object, task: str, width: int | None, tokens: int) -> str | None:
    """Why `answer` cannot be used for `task` (None when it can), for a backend whose embedding is `tokens` x
    `width` (`width` None: the backend has none, and an embedding it returns anyway is never read)."""
    if not isinstance(answer, AugmentedInstruction):
        return f"the backend returned {type(answer).__name__}, not an AugmentedInstruction"
    if answer.instruction != task:
        return f"the answer rewords the instruction as {answer.instruction!r}"
    boxes = [(obj.name, obj.box) for obj in answer.objects]
    if answer.robot_box is not None:
        boxes.append((ROBOT_NAME, answer.robot_box))
    for name, box in boxes:
        try:
            x_min, y_min, x_max, y_max = validate_box(box)
        except (InstructionFormatError, TypeError, ValueError) as error:
            return f"the {name}'s box is not a normalised box ({error})"
        if x_max <= x_min or y_max <= y_min:
            return f"the {name}'s box {list(box)} has zero area"
    if width is None:
        return None
    if answer.embedding is None:
        return "the backend returned no embedding"
    embedding = np.asarray(answer.embedding)
    if embedding.shape != (tokens, width):
        return f"the embedding has shape {embedding.shape}, expected ({tokens}, {width})"
    if not np.isfinite(embedding).all():
        return f"the embedding holds {int((~np.isfinite(embedding)).sum())} non-finite values"
    return None
