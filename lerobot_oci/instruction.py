"""The object-centric instruction as data and as text (paper: "Representation of Position").

An `AugmentedInstruction` keeps the user's words, the referred objects with their normalised boxes and
their direction relative to the robot, and the MLLM embedding the Feature Reuse Mechanism consumes.
`to_text` writes the paper's form, e.g.

    Pick up the polar bear [0.396, 0.682, 0.516, 0.786] to the blue box [0.641, 0.302, 1.000, 0.646].
    The polar bear is on the bottom of the robotic arm [0.052, 0.000, 0.552, 0.342]. ...

and `from_text` reads such text (or an MLLM's looser wording of it) back, refusing what is malformed.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

DIRECTIONS = (
    "right",
    "upper-right",
    "top",
    "upper-left",
    "left",
    "bottom-left",
    "bottom",
    "bottom-right",
)
"""The paper's eight directions, ordered counter-clockwise from "right" in 45-degree sectors."""

ROBOT_NAME = "robotic arm"

Box = tuple[float, float, float, float]


class InstructionFormatError(ValueError):
    """An instruction, box or direction that does not follow the OCI format."""


_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_BOX = rf"\[\s*{_NUMBER}\s*(?:,\s*{_NUMBER}\s*){{3}}\]"
BOX_PATTERN = re.compile(_BOX)
"""A box as the augmented text writes it: four numbers in brackets."""
_DIRECTION_SENTENCE = re.compile(
    rf"\s*The (?P<name>[^.\[\]]+?) is (?:on|to|at) the (?P<direction>[a-z _-]+?)(?: side)? of the "
    rf"{ROBOT_NAME}(?:\s*(?P<robot>{_BOX}))?\s*\.",
    flags=re.IGNORECASE,
)
_AT_SENTENCE = re.compile(rf"\s*The (?P<name>[^.\[\]]+?) is at (?P<box>{_BOX})\s*\.", flags=re.IGNORECASE)
# Looser wordings an MLLM may use for the paper's eight directions.
_DIRECTION_SYNONYMS = {"lower": "bottom", "below": "bottom", "above": "top", "up": "top"}
_ARTICLES = frozenset({"the", "a", "an"})
_SUFFIXES = ("ing", "ed", "es", "s", "e")


def _stem(word: str) -> str:
    """Crude stem, so "sliding cabinet" still counts as named by "slide the cabinet door", "boxes" by "box"."""
    for suffix in _SUFFIXES:
        if word.endswith(suffix) and len(word) - len(suffix) >= 3:
            return word[: -len(suffix)]
    return word


def name_words(text: str) -> list[str]:
    """The words that name things in `text`: lower case, stemmed, articles left out."""
    return [_stem(word) for word in re.findall(r"[a-z0-9]+", text.lower()) if word not in _ARTICLES]


def refers_to(name: str, text: str) -> bool:
    """Whether `text` names the object: every word of its name occurs there, up to case, articles and suffix."""
    said = set(name_words(text))
    words = name_words(name)
    return bool(words) and all(word in said for word in words)


def validate_box(box: tuple[float, ...] | list[float]) -> Box:
    """Return `box` as a float 4-tuple, or raise if it is not a normalised `[xmin, ymin, xmax, ymax]`."""
    values = tuple(float(v) for v in box)
    if len(values) != 4:
        raise InstructionFormatError(f"a box has 4 numbers [xmin, ymin, xmax, ymax], got {list(box)}")
    if not all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in values):
        raise InstructionFormatError(f"box coordinates must lie in [0, 1], got {list(values)}")
    xmin, ymin, xmax, ymax = values
    if xmin > xmax or ymin > ymax:
        raise InstructionFormatError(f"box is inverted (min > max): {list(values)}")
    return values  # type: ignore[return-value]


def parse_box(text: str) -> Box:
    """`[xmin, ymin, xmax, ymax]` with any number of decimals, validated like every other box."""
    numbers = re.findall(_NUMBER, text)
    return validate_box([float(n) for n in numbers])


def normalise_direction(words: str) -> str:
    """The paper's direction for an MLLM's wording ("upper left", "lower-right", "left side")."""
    parts = [_DIRECTION_SYNONYMS.get(part, part) for part in re.split(r"[\s_-]+", words.strip().lower()) if part]
    direction = "-".join(parts)
    if direction not in DIRECTIONS:
        raise InstructionFormatError(f"unknown direction {words!r}; expected one of {', '.join(DIRECTIONS)}")
    return direction


def _parsed_box(text: str) -> Box:
    """A box an MLLM wrote, which must also enclose something: a zero-area box grounds nothing."""
    box = parse_box(text)
    if box[2] <= box[0] or box[3] <= box[1]:
        raise InstructionFormatError(f"box {list(box)} has zero area")
    return box


def _boxed_mentions(body: str) -> list[tuple[str, Box]]:
    """Each box of the instruction with the words before it (back to the previous box or sentence end)."""
    mentions, start = [], 0
    for match in BOX_PATTERN.finditer(body):
        before = re.split(r"[.!?;]", body[start : match.start()])[-1]
        mentions.append((before.strip(), _parsed_box(match.group())))
        start = match.end()
    return mentions


_PHRASE_BREAKS = _ARTICLES | {"of", "on", "in", "into", "onto", "to", "at", "by", "with", "from", "and", "or", "next"}
"""Words after which a noun phrase starts: its name is what follows the last of them."""


def _mention_name(words: str) -> str | None:
    """The noun phrase that ends `words` (one to four words after the last article or preposition), or None."""
    tokens = words.split()
    cuts = [i for i, token in enumerate(tokens) if token.lower() in _PHRASE_BREAKS]
    if cuts and 1 <= len(tokens) - cuts[-1] - 1 <= 4:
        return " ".join(tokens[cuts[-1] + 1 :])
    return None


def _find_box(name: str, body: str, mentions: list[tuple[str, Box]], at_boxes: dict[str, Box]) -> tuple[str, Box]:
    """The name the instruction uses for the object a direction sentence calls `name`, and its box."""
    inlines = list(re.finditer(rf"(?<!\w){re.escape(name)}\s*(?P<box>{_BOX})", body, flags=re.IGNORECASE))
    if len({m["box"] for m in inlines}) > 1:
        raise InstructionFormatError(f"{name!r} could be any of {[m.group() for m in inlines]}")
    if inlines:
        inline = inlines[0]
        said = body[inline.start() : inline.start() + len(name)]
        phrase = _mention_name(re.split(r"[.!?;]", body[: inline.start() + len(name)])[-1])
        # "the polar bear [box]" named "bear" in its sentence: the object keeps the instruction's whole name
        longer = phrase is not None and phrase.lower().endswith(said.lower())
        return phrase if longer else said, _parsed_box(inline["box"])
    exact = {at_name: box for at_name, box in at_boxes.items() if at_name.lower() == name.lower()}
    if exact:
        return next(iter(exact.items()))
    head, words = name_words(name)[-1:], set(name_words(name))

    def names_it(phrase: str) -> bool:  # the same head word, or every word of the name said in the phrase
        return bool(head) and (name_words(phrase)[-1:] == head or words <= set(name_words(phrase)))

    candidates = [(_mention_name(m) or m.split()[-1], box) for m, box in mentions if m and names_it(m)]
    candidates += [(at_name, box) for at_name, box in at_boxes.items() if names_it(at_name)]
    if not candidates:
        raise InstructionFormatError(f"no box for {name!r}")
    overlap = [len(words & set(name_words(candidate))) for candidate, _ in candidates]
    best = [c for c, score in zip(candidates, overlap, strict=True) if score == max(overlap)]
    if len({box for _, box in best}) > 1:
        raise InstructionFormatError(f"{name!r} could be any of {[c for c, _ in best]}")
    return best[0]


def format_box(box: Box) -> str:
    """The paper's box text: three decimals, e.g. `[0.396, 0.682, 0.516, 0.786]`."""
    return "[" + ", ".join(f"{v:.3f}" for v in box) + "]"


def box_center(box: Box) -> tuple[float, float]:
    return (box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0


def box_iou(a: Sequence[float], b: Sequence[float]) -> float:
    """Intersection over union of two [xmin, ymin, xmax, ymax] boxes (tuples or arrays); two empty boxes
    score 1 if they are the same box, else 0."""
    inter = max(0.0, min(a[2], b[2]) - max(a[0], b[0])) * max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else float(tuple(a) == tuple(b))


def _side(low: float, high: float, ref_low: float, ref_high: float) -> int:
    """-1 if [low, high] lies wholly before [ref_low, ref_high], +1 if wholly after, 0 if they overlap."""
    if high < ref_low:
        return -1
    if low > ref_high:
        return 1
    return 0


_BY_SIDES = {
    (1, 0): "right",
    (-1, 0): "left",
    (0, -1): "top",
    (0, 1): "bottom",
    (1, -1): "upper-right",
    (-1, -1): "upper-left",
    (1, 1): "bottom-right",
    (-1, 1): "bottom-left",
}


def relative_direction(box: Box, robot_box: Box) -> str:
    """Direction of `box` seen from the robot, in image coordinates (y grows downwards).

    As in the paper's example (a box right of the arm and reaching lower is "on the right"), each axis
    compares extents: an object wholly right of the robot's box, with overlapping rows, is "right"; wholly
    right and wholly below is "bottom-right". Boxes that touch count as overlapping. An object overlapping
    the robot on both axes takes the 45-degree sector of its centre seen from the robot's centre (a
    boundary goes to the counter-clockwise neighbour), and one whose centre is the robot's is "bottom",
    the side the arm reaches to.
    """
    sides = (
        _side(box[0], box[2], robot_box[0], robot_box[2]),
        _side(box[1], box[3], robot_box[1], robot_box[3]),
    )
    if sides != (0, 0):
        return _BY_SIDES[sides]
    cx, cy = box_center(box)
    rx, ry = box_center(robot_box)
    dx, dy = cx - rx, ry - cy
    if abs(dx) < 1e-9 and abs(dy) < 1e-9:
        return "bottom"
    angle = math.degrees(math.atan2(dy, dx)) % 360.0
    return DIRECTIONS[math.floor((angle + 22.5) / 45.0) % 8]


@dataclass(frozen=True)
class GroundedObject:
    """One referred object: its name as the instruction says it, its box and its direction to the robot."""

    name: str
    box: Box
    direction: str

    def __post_init__(self) -> None:
        if not self.name.strip():
            raise InstructionFormatError("a grounded object needs a non-empty name")
        object.__setattr__(self, "box", validate_box(self.box))
        if self.direction not in DIRECTIONS:
            raise InstructionFormatError(
                f"unknown direction {self.direction!r}; expected one of {', '.join(DIRECTIONS)}"
            )


@dataclass
class AugmentedInstruction:
    """The user's instruction with its referred objects grounded, and the MLLM's embedding (or None)."""

    instruction: str
    objects: list[GroundedObject] = field(default_factory=list)
    robot_box: Box | None = None
    embedding: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not self.instruction.strip():
            raise InstructionFormatError("the instruction is empty")
        if self.robot_box is not None:
            self.robot_box = validate_box(self.robot_box)
        if self.objects and self.robot_box is None:
            raise InstructionFormatError("grounded objects need the robot's box for their directions")

    @classmethod
    def plain(cls, instruction: str) -> AugmentedInstruction:
        """The instruction left as the user wrote it (no objects, no embedding)."""
        return cls(instruction=instruction)

    @classmethod
    def from_boxes(
        cls,
        instruction: str,
        boxes: dict[str, Box],
        robot_box: Box,
        embedding: np.ndarray | None = None,
    ) -> AugmentedInstruction:
        """Ground the named objects, deriving each direction from its box and the robot's box."""
        objects = [
            GroundedObject(name, box, relative_direction(validate_box(box), validate_box(robot_box)))
            for name, box in boxes.items()
        ]
        return cls(instruction, objects, robot_box, embedding)

    @classmethod
    def from_text(cls, text: str) -> AugmentedInstruction:
        """Read an augmented instruction (the paper's form, or an MLLM's looser one) back into data.

        Objects come from the direction sentences ("The X is on the D of the robotic arm [box]."); each one's
        box is the one right after its name in the instruction, or in "The X is at [box].", or else the one
        after the mention that names the same thing more loosely (the paper's own example calls the "polar
        bear [box]" of its instruction "The white polar bear" in its sentence: same head word, other words
        dropped or added, any case, articles and plurals); the object takes the instruction's name for it. Text
        with no direction sentence and no bracket is a plain instruction. Boxes out of [0, 1], inverted or of
        zero area, unknown directions, objects without a box or with two candidates, brackets left unread (a
        half-parsed answer) and text with no instruction left raise `InstructionFormatError`.
        """
        if not isinstance(text, str) or not text.strip():
            raise InstructionFormatError("the augmented instruction is empty")
        directions = list(_DIRECTION_SENTENCE.finditer(text))
        if not directions:
            if "[" in text or "]" in text:
                raise InstructionFormatError(
                    "no direction sentence could be read, yet the text has brackets (a box that is not four "
                    f"numbers, or a phrasing the parser does not know): {text!r}"
                )
            return cls.plain(text.strip())
        robot_boxes = {_parsed_box(m["robot"]) for m in directions if m["robot"]}
        if len(robot_boxes) != 1:
            raise InstructionFormatError(f"expected one box for the {ROBOT_NAME}, found {len(robot_boxes)}")
        body = _DIRECTION_SENTENCE.sub("", text)
        at_boxes = {m["name"].strip(): _parsed_box(m["box"]) for m in _AT_SENTENCE.finditer(body)}
        body = _AT_SENTENCE.sub("", body)
        if re.search(r"[\[\]]", BOX_PATTERN.sub("", body)):
            raise InstructionFormatError(f"brackets left unread (a box that is not four numbers?) in {text!r}")
        mentions = _boxed_mentions(body)
        objects = [
            GroundedObject(*_find_box(m["name"].strip(), body, mentions, at_boxes), normalise_direction(m["direction"]))
            for m in directions
        ]
        objects = list(dict.fromkeys(objects))  # a sentence an MLLM repeated adds no object
        # `to_text` ends the user's words with a full stop before its sentences; that stop is not theirs.
        instruction = re.sub(rf"\s*{_BOX}", "", body).strip().removesuffix(".").rstrip()
        if not re.search(r"\w", instruction):
            raise InstructionFormatError(f"no instruction left in {text!r} once the positions are read")
        return cls(instruction, objects, robot_boxes.pop())

    def to_record(self) -> dict:
        """The instruction, objects and robot box as JSON-ready data (the embedding is stored apart)."""
        return {
            "instruction": self.instruction,
            "objects": [{"name": o.name, "box": list(o.box), "direction": o.direction} for o in self.objects],
            "robot_box": None if self.robot_box is None else list(self.robot_box),
        }

    @classmethod
    def from_record(cls, record: dict, embedding: np.ndarray | None = None) -> AugmentedInstruction:
        """Rebuild from `to_record`'s data, validating every box and direction again."""
        try:
            objects = [GroundedObject(o["name"], tuple(o["box"]), o["direction"]) for o in record["objects"]]
            return cls(record["instruction"], objects, record["robot_box"], embedding)
        except (KeyError, TypeError) as error:
            raise InstructionFormatError(f"not an augmented-instruction record ({error!r}): {record}") from None

    def to_text(self, use_absolute_position: bool = True, use_relative_position: bool = True) -> str:
        """Write the paper's augmented instruction; the flags drop the boxes or the direction sentences.

        Each object's box goes right after the first mention of its name in the user's words; an object
        the instruction does not name verbatim is described in a sentence of its own.
        """
        text = self.instruction.strip()
        sentences: list[str] = []
        for obj in self.objects:
            match = re.search(re.escape(obj.name), text, flags=re.IGNORECASE) if use_absolute_position else None
            if match:
                text = f"{text[: match.end()]} {format_box(obj.box)}{text[match.end() :]}"
            elif use_absolute_position:
                sentences.append(f"The {obj.name} is at {format_box(obj.box)}.")
        if use_relative_position and self.objects:
            robot = ROBOT_NAME + (f" {format_box(self.robot_box)}" if use_absolute_position else "")
            sentences += [f"The {obj.name} is on the {obj.direction} of the {robot}." for obj in self.objects]
        if not sentences:
            return text
        if text[-1] not in ".!?":
            text += "."
        return " ".join([text, *sentences])
