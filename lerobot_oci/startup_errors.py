"""One line for the LeRobot start-up failures that happen before any OCI code runs.

A missing `--policy.path` or `--dataset.root` fails inside LeRobot's own config and dataset code, where
huggingface_hub takes the path for a Hub repo id: 50 to 200 lines of traceback whose last line names neither the
flag nor the fix. The plugin's entry module installs `excepthook`, which keeps Python's traceback and adds one
line last, naming the flag and what to give instead. Any other error prints exactly as before.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Iterator
from pathlib import Path

from huggingface_hub.errors import HFValidationError, LocalEntryNotFoundError

CHECKPOINT_HINT = "give a checkpoint's folder (.../checkpoints/last/pretrained_model) or a Hub repo id (org/name)"
DATASET_HINT = "give the folder that holds meta/info.json, or record one: lerobot-oci record-kitchen --help"
# huggingface_hub's wording: "Repo id must be in the form ...: '/no/such/ckpt'. Use `repo_type` argument if needed."
REPO_ID = re.compile(r": '(?P<value>[^']*)'\. ")
# LeRobot's PreTrainedConfig.from_pretrained: "config.json not found [on the HuggingFace Hub] in <id>".
MISSING_CONFIG = re.compile(r"^config\.json not found (?P<hub>on the HuggingFace Hub )?in (?P<value>.+)$")


def restate(error: BaseException, argv: list[str]) -> str | None:
    """The one line for `error` (an uncaught exception, with its causes), or None when it is none of these."""
    for cause in _chain(error):
        if isinstance(cause, HFValidationError) and (match := REPO_ID.search(str(cause))):
            value = match["value"]
            return f"{_flag(argv, value)}: no such folder on this machine, and not a Hub repo id; {CHECKPOINT_HINT}"
        if isinstance(cause, FileNotFoundError) and (match := MISSING_CONFIG.match(str(cause))):
            value = match["value"]
            where = (
                "not a folder here, and the Hub has no such checkpoint or cannot be reached (HF_HUB_OFFLINE?)"
                if match["hub"]
                else "the folder has no config.json"
            )
            return f"{_flag(argv, value)}: {where}; {CHECKPOINT_HINT}"
        if isinstance(cause, LocalEntryNotFoundError) and (flag := _given(argv, "--policy.path")):
            # Offline, huggingface_hub says neither the repo id nor the file it looked for.
            return f"{flag}: not a folder here, and not in this machine's Hugging Face cache; {CHECKPOINT_HINT}"
        if isinstance(cause, FileNotFoundError) and str(cause.filename or "").endswith("meta/info.json"):
            root = str(Path(cause.filename).parents[1])
            return f"{_flag(argv, root)}: no LeRobot dataset there (no meta/info.json); {DATASET_HINT}"
    return None


def excepthook(kind: type[BaseException], error: BaseException, traceback) -> None:
    """Python's report of an uncaught exception, then `restate`'s line when there is one."""
    sys.__excepthook__(kind, error, traceback)
    line = restate(error, sys.argv)
    if line is not None:
        print(f"lerobot-oci: {line}", file=sys.stderr)


def install_excepthook() -> None:
    """Wrap the interpreter's default hook only: a hook another tool installed is left alone."""
    if sys.excepthook is sys.__excepthook__:
        sys.excepthook = excepthook


def _chain(error: BaseException) -> Iterator[BaseException]:
    """`error` and what it was raised from or during, innermost last, each once."""
    seen: set[int] = set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        yield error
        error = error.__cause__ or error.__context__


def _flags(argv: list[str]) -> Iterator[tuple[str, str]]:
    """(name, value) for each `--name=value` argument, in order."""
    for arg in argv:
        name, equals, value = arg.partition("=")
        if equals and name.startswith("--"):
            yield name, value


def _flag(argv: list[str], value: str) -> str:
    """ "`--name=value`" for the flag the user gave `value` with (a path compared as a path), else "'value'"."""
    for name, given in _flags(argv):
        if _same(given, value):
            return f"`{name}={given}`"
    return f"'{value}'"


def _given(argv: list[str], name: str) -> str | None:
    """ "`--name=value`" when the user gave `name` a value that is not a folder here, else None."""
    for flag, value in _flags(argv):
        if flag == name and not Path(value).expanduser().is_dir():
            return f"`{flag}={value}`"
    return None


def _same(given: str, value: str) -> bool:
    return given == value or Path(given).expanduser().absolute() == Path(value).expanduser().absolute()
