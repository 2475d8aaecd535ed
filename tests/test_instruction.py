"""The augmented instruction's text form and the eight directions."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from lerobot_oci import AugmentedInstruction, GroundedObject, InstructionFormatError
from lerobot_oci.instruction import relative_direction

ROBOT = (0.052, 0.0, 0.552, 0.342)
PAPER_TEXT = (
    "Pick up the polar bear [0.396, 0.682, 0.516, 0.786] to the blue box [0.641, 0.302, 1.000, 0.646]. "
    "The polar bear is on the bottom of the robotic arm [0.052, 0.000, 0.552, 0.342]. "
    "The blue box is on the right of the robotic arm [0.052, 0.000, 0.552, 0.342]."
)


def _paper_example() -> AugmentedInstruction:
    return AugmentedInstruction.from_boxes(
        "Pick up the polar bear to the blue box",
        {"polar bear": (0.396, 0.682, 0.516, 0.786), "blue box": (0.641, 0.302, 1.0, 0.646)},
        ROBOT,
    )


def test_paper_example_is_written_in_the_papers_form():
    augmented = _paper_example()
    assert [o.direction for o in augmented.objects] == ["bottom", "right"]
    assert augmented.to_text() == PAPER_TEXT


def test_ablation_flags_drop_boxes_or_directions():
    augmented = _paper_example()
    assert augmented.to_text(use_relative_position=False) == (
        "Pick up the polar bear [0.396, 0.682, 0.516, 0.786] to the blue box [0.641, 0.302, 1.000, 0.646]"
    )
    assert augmented.to_text(use_absolute_position=False) == (
        "Pick up the polar bear to the blue box. The polar bear is on the bottom of the robotic arm. "
        "The blue box is on the right of the robotic arm."
    )
    assert augmented.to_text(False, False) == "Pick up the polar bear to the blue box"


def test_plain_instruction_passes_through():
    assert AugmentedInstruction.plain("open the microwave").to_text() == "open the microwave"


def test_object_not_named_in_the_instruction_gets_its_own_sentence():
    augmented = AugmentedInstruction.from_boxes("open it", {"microwave": (0.1, 0.5, 0.3, 0.7)}, ROBOT)
    assert (
        augmented.to_text(use_relative_position=False) == "open it. The microwave is at [0.100, 0.500, 0.300, 0.700]."
    )
    assert augmented.to_text().startswith(
        "open it. The microwave is at [0.100, 0.500, 0.300, 0.700]. The microwave is on"
    )


ROBOT_CENTRE_BOX = (0.4, 0.4, 0.6, 0.6)  # centre (0.5, 0.5)


@pytest.mark.parametrize(
    ("centre", "direction"),
    [
        ((0.9, 0.5), "right"),
        ((0.1, 0.5), "left"),
        ((0.5, 0.1), "top"),
        ((0.5, 0.9), "bottom"),
        ((0.9, 0.1), "upper-right"),
        ((0.1, 0.1), "upper-left"),
        ((0.1, 0.9), "bottom-left"),
        ((0.9, 0.9), "bottom-right"),
        ((0.9, 0.64), "right"),  # wholly right, rows overlap: right even though it reaches lower
        ((0.9, 0.66), "bottom-right"),  # wholly right and wholly below
        ((0.65, 0.5), "right"),  # touching the robot's box: overlapping, centre due right
        ((0.6, 0.5 - 0.1 * 0.41421356), "right"),  # overlapping, centre at 22.4 degrees
        ((0.6, 0.5 - 0.1 * 0.41521356), "upper-right"),  # overlapping, centre just past 22.5 degrees
        ((0.55, 0.45), "upper-right"),  # overlapping the robot, centre off to the upper right
        ((0.5, 0.5), "bottom"),  # same centre as the robot: documented fallback
    ],
)
def test_eight_directions(centre, direction):
    cx, cy = centre
    box = (cx - 0.05, cy - 0.05, cx + 0.05, cy + 0.05)
    assert relative_direction(box, ROBOT_CENTRE_BOX) == direction


@pytest.mark.parametrize(
    ("box", "message"),
    [
        ((0.1, 0.2, 1.2, 0.4), "must lie in \\[0, 1\\]"),
        ((0.5, 0.2, 0.1, 0.4), "inverted"),
        ((0.1, 0.2, 0.3), "4 numbers"),
    ],
)
def test_bad_boxes_are_refused(box, message):
    with pytest.raises(InstructionFormatError, match=message):
        GroundedObject("cube", box, "left")


def test_unknown_direction_and_empty_instruction_are_refused():
    with pytest.raises(InstructionFormatError, match="unknown direction 'north'"):
        GroundedObject("cube", (0.1, 0.1, 0.2, 0.2), "north")
    with pytest.raises(InstructionFormatError, match="instruction is empty"):
        AugmentedInstruction.plain("  ")
    assert issubclass(InstructionFormatError, ValueError)


def test_parser_reads_the_papers_example_back():
    parsed = AugmentedInstruction.from_text(PAPER_TEXT)
    assert parsed.instruction == "Pick up the polar bear to the blue box", "the stop before the sentences is ours"
    assert [(o.name, o.box, o.direction) for o in parsed.objects] == [
        ("polar bear", (0.396, 0.682, 0.516, 0.786), "bottom"),
        ("blue box", (0.641, 0.302, 1.0, 0.646), "right"),
    ]
    assert parsed.robot_box == (0.052, 0.0, 0.552, 0.342)
    assert parsed.to_text() == PAPER_TEXT


_names = st.sampled_from(["microwave", "light switch", "knob", "sliding cabinet", "red cube", "hinged door"])
_coords = st.integers(0, 1000).map(lambda v: v / 1000)


@st.composite
def _boxes(draw):
    """Boxes that enclose something: the parser refuses a zero-area box as grounding nothing."""
    x0, x1 = sorted(draw(st.lists(_coords, min_size=2, max_size=2, unique=True)))
    y0, y1 = sorted(draw(st.lists(_coords, min_size=2, max_size=2, unique=True)))
    return (x0, y0, x1, y1)


@given(
    names=st.lists(_names, min_size=1, max_size=3, unique=True),
    boxes=st.lists(_boxes(), min_size=3, max_size=3),
    robot=_boxes(),
    verb=st.sampled_from(["Open the", "Push the {} next to the", "Turn on the"]),
)
def test_written_text_parses_back_to_the_same_objects(names, boxes, robot, verb):
    instruction = f"{verb.format(names[-1])} {names[0]}"
    written = AugmentedInstruction.from_boxes(instruction, dict(zip(names, boxes, strict=False)), robot)
    parsed = AugmentedInstruction.from_text(written.to_text())
    assert [(o.name, o.box, o.direction) for o in parsed.objects] == [
        (o.name, o.box, o.direction) for o in written.objects
    ]
    assert parsed.robot_box == written.robot_box
    assert parsed.instruction.rstrip(".") == instruction
    assert parsed.to_text() == written.to_text()


def test_parser_accepts_an_mllms_looser_answer():
    answer = (
        "open the microwave door [0.1, 0.45, 0.52, 0.8]. "
        "The microwave door is to the lower left side of the robotic arm [0.58,0.5,1,0.77]."
    )
    parsed = AugmentedInstruction.from_text(answer)
    assert parsed.objects == [GroundedObject("microwave door", (0.1, 0.45, 0.52, 0.8), "bottom-left")]
    assert parsed.robot_box == (0.58, 0.5, 1.0, 0.77) and parsed.instruction == "open the microwave door"


def test_text_without_positions_is_a_plain_instruction():
    assert AugmentedInstruction.from_text("  turn on the light switch ") == AugmentedInstruction.plain(
        "turn on the light switch"
    )


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("Open it [0.1, 0.1, 1.2, 0.3]. The it is on the left of the robotic arm [0, 0, 1, 1].", r"\[0, 1\]"),
        ("Open it [0.5, 0.1, 0.2, 0.3]. The it is on the left of the robotic arm [0, 0, 1, 1].", "inverted"),
        ("Open it [0.1, 0.1, 0.2, 0.3]. The it is on the north of the robotic arm [0, 0, 1, 1].", "unknown direction"),
        ("Open it. The it is on the left of the robotic arm [0, 0, 1, 1].", "no box for 'it'"),
        ("Open it [0.1, 0.1, 0.2, 0.3]. The it is on the left of the robotic arm.", "one box for the robotic arm"),
        (
            "[0.1, 0.1, 0.2, 0.3]. The x is at [0.1, 0.1, 0.2, 0.3]. "
            "The x is on the left of the robotic arm [0, 0, 1, 1].",
            "no instruction left",
        ),
        ("", "empty"),
        ("Open it [0.1, 0.1, 0.1, 0.3]. The it is on the left of the robotic arm [0, 0, 1, 1].", "zero area"),
        ("Open it [0.1, 0.1, 0.3]. The it is on the left of the robotic arm [0, 0, 1, 1].", "brackets left unread"),
        ("Open the door [0.1, 0.1, 0.2, 0.3].", "no direction sentence could be read"),
    ],
)
def test_parser_refuses_bad_text_with_a_clear_error(text, message):
    with pytest.raises(InstructionFormatError, match=message):
        AugmentedInstruction.from_text(text)
