"""The tiny VLM's word-level vocabulary and its answer grammar (objects, boxes as location bins, directions).

Answers are not text but a short token grammar, so that a box is four classification choices over location
bins instead of a dozen digit tokens:

    rewrite:   (name words, <box>, 4 loc, <dir:*>) per object, <robot>, 4 loc, <eos>
    referring: 4 loc, <eos>

`decode_answer` reads that grammar back and refuses anything else with `InstructionFormatError`.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable, Sequence
from pathlib import Path

from lerobot_oci.instruction import DIRECTIONS, AugmentedInstruction, Box, InstructionFormatError, validate_box
from lerobot_oci.mllm.tuning import SAMPLE_KINDS, TuningSample

PAD, BOS, EOS, UNK, BOX, ROBOT = "<pad>", "<bos>", "<eos>", "<unk>", "<box>", "<robot>"
SPECIALS = (PAD, BOS, EOS, UNK, BOX, ROBOT)
_WORD = re.compile(r"[a-z]+|[0-9]|[^\sa-z0-9]")

DecodedObject = tuple[str, Box, str]
"""(name, box, direction); a referring answer's one object has name "" and direction ""."""


def tokenize(text: str) -> list[str]:
    """Lowercased words, single digits and single punctuation marks."""
    return _WORD.findall(text.lower())


def direction_token(direction: str) -> str:
    return f"<dir:{direction}>"


def loc_token(k: int) -> str:
    return f"<loc_{k}>"


class TinyVocabulary:
    """Specials, the eight direction tokens and `bins` location tokens first, then the words, in that order."""

    def __init__(self, words: Sequence[str], bins: int = 128, name_words: Iterable[str] = ()):
        if bins < 2:
            raise ValueError(f"a vocabulary needs at least 2 location bins, got {bins}")
        self.bins = bins
        self.words = list(words)
        self.tokens = [*SPECIALS, *map(direction_token, DIRECTIONS), *map(loc_token, range(bins)), *self.words]
        if len(set(self.tokens)) != len(self.tokens):
            raise ValueError("the vocabulary's words repeat or collide with its special tokens")
        self.index = {token: i for i, token in enumerate(self.tokens)}
        self.pad, self.bos, self.eos, self.unk, self.box, self.robot = (self.index[t] for t in SPECIALS)
        self.first_direction = len(SPECIALS)
        self.first_loc = self.first_direction + len(DIRECTIONS)
        self.first_word = self.first_loc + bins
        self.name_words = sorted(set(name_words))
        if not set(self.name_words) <= set(self.words):
            raise ValueError(f"name words {sorted(set(self.name_words) - set(self.words))} are not in the vocabulary")
        self.name_ids = [self.index[w] for w in self.name_words]
        """The words object names are made of: the only words a rewrite answer may spell a name with."""

    def __len__(self) -> int:
        return len(self.tokens)

    @classmethod
    def build(cls, samples: Iterable[TuningSample], bins: int = 128) -> TinyVocabulary:
        """Every word of the training prompts and object names (sorted, so a set gives one vocabulary)."""
        words: set[str] = set()
        names: set[str] = set()
        for sample in samples:
            words.update(tokenize(sample.prompt))
            for obj in sample.grounded.objects:
                names.update(tokenize(obj.name))
        return cls(sorted(words | names), bins, names)

    def save(self, path: str | Path) -> None:
        record = {"bins": self.bins, "words": self.words, "name_words": self.name_words}
        Path(path).write_text(json.dumps(record, indent=1))

    @classmethod
    def load(cls, path: str | Path) -> TinyVocabulary:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no vocabulary file at {path}")
        try:
            record = json.loads(path.read_text())
            return cls(record["words"], int(record["bins"]), record["name_words"])
        except (KeyError, TypeError, ValueError) as error:  # JSONDecodeError is a ValueError
            raise ValueError(f"{path} is not a tiny-VLM vocabulary ({error})") from None

    # Encoding ---------------------------------------------------------------------------------------------------

    def encode_prompt(self, text: str) -> list[int]:
        return [self.index.get(word, self.unk) for word in tokenize(text)]

    def quantise(self, value: float) -> int:
        return min(math.floor(value * self.bins), self.bins - 1)

    def dequantise(self, k: int) -> float:
        return (k + 0.5) / self.bins

    def answer_tokens(self, kind: str, grounded: AugmentedInstruction) -> list[tuple[int, float | None]]:
        """The target as (token id, coordinate) pairs: loc tokens keep the exact coordinate they quantise, so
        training can spread a soft target around it; other tokens carry None."""
        if kind == "referring":
            if len(grounded.objects) != 1:
                raise ValueError(f"a referring answer has one object, got {len(grounded.objects)}")
            return [*self._box_tokens(grounded.objects[0].box), (self.eos, None)]
        if kind != "rewrite":
            raise ValueError(f"unknown sample kind {kind!r}")
        if grounded.robot_box is None:
            raise ValueError("a rewrite answer needs the robot's box")
        tokens: list[tuple[int, float | None]] = []
        for obj in grounded.objects:
            tokens += [(self.index.get(word, self.unk), None) for word in tokenize(obj.name)]
            tokens += [(self.box, None), *self._box_tokens(obj.box), (self.index[direction_token(obj.direction)], None)]
        return [*tokens, (self.robot, None), *self._box_tokens(grounded.robot_box), (self.eos, None)]

    def _box_tokens(self, box: Box) -> list[tuple[int, float | None]]:
        return [(self.first_loc + self.quantise(v), float(v)) for v in box]

    # Decoding ---------------------------------------------------------------------------------------------------

    def is_loc(self, token: int) -> bool:
        return self.first_loc <= token < self.first_word

    def is_direction(self, token: int) -> bool:
        return self.first_direction <= token < self.first_loc

    def decode_answer(self, ids: Sequence[int], kind: str) -> tuple[list[DecodedObject], Box | None]:
        """Objects as (name, box, direction) and the robot's box; a referring answer is one object with name ""
        and direction "", and no robot box. A leading <bos> is skipped and everything after <eos> ignored."""
        ids = [int(i) for i in ids]
        if ids and ids[0] == self.bos:
            ids = ids[1:]
        if self.eos not in ids:
            raise InstructionFormatError(f"the answer has no {EOS}: {self.describe(ids)}")
        answer = _Reader(self, ids[: ids.index(self.eos)])
        if kind == "referring":
            box = answer.box()
            answer.end()
            return [("", box, "")], None
        if kind != "rewrite":
            raise ValueError(f"unknown sample kind {kind!r}")
        objects = []
        while answer.current() != self.robot:
            name = answer.name()
            answer.expect(self.box, "after an object's name")
            box = answer.box()
            objects.append((name, box, answer.direction()))
        answer.expect(self.robot, "before the robot's box")
        robot = answer.box()
        answer.end()
        return objects, robot

    def describe(self, ids: Sequence[int]) -> str:
        return " ".join(self.tokens[i] if 0 <= i < len(self.tokens) else f"<?{i}>" for i in ids)


class AnswerGrammar:
    """Which tokens may come next in an answer, for constrained decoding: the model still chooses among the
    legal tokens, so an answer is its own, but it can no longer write a word where a coordinate belongs, an
    inverted box or a name spelled with words no object name uses.

    The prompt's kind decides the answer's form: a referring prompt is answered with a box, a rewrite prompt
    with named objects (or none) and the robot's box, so a rewrite can never come back as a bare box. Only the
    layout the vocabulary fixes is needed (specials, directions, then `bins` location tokens), plus the ids of
    the name words, so the model can carry it in its config."""

    def __init__(self, vocab_size: int, bins: int, name_ids: Sequence[int], max_name_words: int = 4):
        first_loc = len(SPECIALS) + len(DIRECTIONS)
        self.first_loc, self.bins, self.max_name_words = first_loc, bins, max_name_words
        self.name_ids = set(name_ids)
        index = {token: i for i, token in enumerate(SPECIALS)}
        self.eos, self.box, self.robot, self.pad = index[EOS], index[BOX], index[ROBOT], index[PAD]

        def mask(ids: Iterable[int]) -> list[bool]:
            allowed = set(ids)
            return [i in allowed for i in range(vocab_size)]

        locs = range(first_loc, first_loc + bins)
        names = sorted(self.name_ids)
        self.masks = {
            "start": mask([*names, self.robot]),
            "name": mask([*names, self.box]),
            "name_full": mask([self.box]),
            "loc": mask(locs),
            "direction": mask(range(len(SPECIALS), first_loc)),
            "object_done": mask([*names, self.robot]),
            "eos": mask([self.eos]),
            "pad": mask([self.pad]),
        }

    def next_rule(self, prefix: Sequence[int], kind: str) -> tuple[str, int]:
        """The rule for the token after `prefix` (no <bos>) of a `kind` answer ("referring" or "rewrite"), and
        the lowest location bin allowed (0 if any)."""
        if kind not in SAMPLE_KINDS:
            raise ValueError(f"unknown answer kind {kind!r}; expected one of {', '.join(SAMPLE_KINDS)}")
        if self.eos in prefix:
            return "pad", 0
        referring = kind == "referring"
        state, locs, after_box = ("box" if referring else "start"), [], ("eos" if referring else "direction")
        for token in prefix:
            if state == "box":
                locs.append(token - self.first_loc)
                if len(locs) == 4:
                    state = after_box
            elif token == self.box:
                state, locs, after_box = "box", [], "direction"
            elif token == self.robot:
                state, locs, after_box = "box", [], "eos"
            elif token in self.name_ids:
                state = "name"
            else:  # a direction token closes an object
                state = "object_done"
        if state == "box":
            return "loc", locs[len(locs) - 2] if len(locs) >= 2 else 0
        if state == "name":
            words = 0
            for token in reversed(prefix):
                if token not in self.name_ids:
                    break
                words += 1
            return ("name" if words < self.max_name_words else "name_full"), 0
        return state, 0


class _Reader:
    """A cursor over an answer's tokens (without <eos>) that names the grammar rule a bad token breaks."""

    def __init__(self, vocab: TinyVocabulary, ids: list[int]):
        self.vocab, self.ids, self.at = vocab, ids, 0

    def fail(self, what: str) -> InstructionFormatError:
        found = self.vocab.describe(self.ids[self.at : self.at + 1]) or "the end"
        return InstructionFormatError(
            f"expected {what} at token {self.at}, found {found} in: {self.vocab.describe(self.ids)}"
        )

    def current(self) -> int | None:
        return self.ids[self.at] if self.at < len(self.ids) else None

    def expect(self, token: int, where: str) -> None:
        if self.current() != token:
            raise self.fail(f"{self.vocab.tokens[token]} {where}")
        self.at += 1

    def name(self) -> str:
        words = []
        while (token := self.current()) is not None and token >= self.vocab.first_word:
            words.append(self.vocab.tokens[token])
            self.at += 1
        if not words:
            raise self.fail("an object's name (words)")
        return " ".join(words)

    def box(self) -> Box:
        values = []
        for _ in range(4):
            token = self.current()
            if token is None or not self.vocab.is_loc(token):
                raise self.fail(f"a location token (box coordinate {len(values) + 1} of 4)")
            values.append(self.vocab.dequantise(token - self.vocab.first_loc))
            self.at += 1
        return validate_box(values)

    def direction(self) -> str:
        token = self.current()
        if token is None or not self.vocab.is_direction(token):
            raise self.fail("a direction token after the object's box")
        self.at += 1
        return DIRECTIONS[token - self.vocab.first_direction]

    def end(self) -> None:
        if self.at != len(self.ids):
            raise self.fail(EOS)
