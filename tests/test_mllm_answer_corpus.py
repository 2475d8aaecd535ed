"""The parser on a corpus of answers as LLaVA-, Florence-2- and Qwen-style models phrase them
(`tests/data/mllm_answers.json`): each reads to the objects, directions and robot box written beside it by
hand, or is refused with the reason given there."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from lerobot_oci.instruction import AugmentedInstruction, InstructionFormatError

CORPUS = json.loads((Path(__file__).parent / "data" / "mllm_answers.json").read_text())
PAPER_ROBOT = [0.052, 0.0, 0.552, 0.342]


def test_the_corpus_covers_thirty_answers_of_every_style():
    styles = [entry["style"] for entry in CORPUS["answers"]]
    assert len(styles) >= 30 and {"paper", "llava", "florence2", "qwen"} <= set(styles)


@pytest.mark.parametrize("entry", CORPUS["answers"], ids=lambda entry: entry["answer"][:60])
def test_each_answer_reads_as_written_beside_it(entry):
    if "error" in entry:
        with pytest.raises(InstructionFormatError, match=re.escape(entry["error"])):
            AugmentedInstruction.from_text(entry["answer"])
        return
    parsed = AugmentedInstruction.from_text(entry["answer"])
    assert parsed.instruction == entry["instruction"]
    assert [[o.name, list(o.box), o.direction] for o in parsed.objects] == entry["objects"]
    if entry["objects"]:
        assert list(parsed.robot_box) == entry.get("robot_box", PAPER_ROBOT)
