"""Bad command-line values, said in one line by LeRobot's own CLIs.

`lerobot-train` and `lerobot-eval` parse their flags with draccus, which wraps a config's `ValueError` in its
own `ParsingError` at the end of a long traceback, the message buried above it; a draccus `DecodingError`
instead is what LeRobot's parser catches and prints as one line (``error: `env.task`: ...``), exiting 1. So
the configs raise `FlagError` for a value that cannot work.
"""

from __future__ import annotations

from collections.abc import Callable

import draccus
from draccus.utils import DecodingError, ParsingError


class FlagError(DecodingError):
    """`--<flag>=<value>` cannot work; the message says why and what to give instead."""

    def __init__(self, flag: str, message: str):
        super().__init__(tuple(flag.split(".")), message)


def checked[T](flag: str, read: Callable[[str], T], value: str) -> T:
    """`read(value)`, its `ValueError` restated as the flag's `FlagError`."""
    try:
        return read(value)
    except ValueError as error:
        raise FlagError(flag, str(error)) from None


def parse_flags[C](config_class: type[C], flags: list[str], command: str) -> C:
    """`draccus.parse` for the project's own dotted-flag commands, a bad flag said as one line `command: why`
    (exit status 1) instead of a traceback; draccus's reason, or the config's when it has one."""
    try:
        return draccus.parse(config_class, args=flags)
    except DecodingError as error:  # names the flag already: "`mllm.embedding_tokens`: Couldn't parse 'many'"
        raise SystemExit(f"{command}: {error}") from None
    except ParsingError as error:  # "Couldn't instantiate class ..." over the config's own reason
        raise SystemExit(f"{command}: {error.__cause__ or error}") from None
