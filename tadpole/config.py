"""Frozen config dataclasses -> argparse flags, with each field's help text as its --help."""

from __future__ import annotations

import argparse
import dataclasses
import re
import types
import typing
from typing import Any, Literal, TypeVar, get_args, get_origin

C = TypeVar("C")


class ArgumentParser(argparse.ArgumentParser):
    """argparse with a one-line error: `tadpole run: --scorer: invalid choice ... (see -h)`."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


_SAYS_DEFAULT = re.compile(r"\bunset\b|\bdefault:|\(default|%\(default\)")
"""A help text that already says what the flag is when it is not given."""


def _shows_default(help_text: str, default: Any, is_flag: bool) -> bool:
    """Whether to append "(default: X)": each default is stated once. Not for a switch
    (`--x/--no-x`), a None default (the help says what unset means, or nothing is set), or a
    help text that already says it (`unset: ...`, `default: ...`)."""
    if not help_text or is_flag or default is None:
        return False
    return _SAYS_DEFAULT.search(help_text) is None


def add_arguments(parser: argparse.ArgumentParser, cls: type) -> None:
    """One flag per field of the dataclass `cls` (`max_batch` -> `--max-batch`)."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        hint = hints[f.name]
        if f.default is not dataclasses.MISSING:
            default: Any = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = None
        kwargs: dict[str, Any] = {"help": f.metadata.get("help", ""), "default": default}
        origin = get_origin(hint)
        if origin in (typing.Union, types.UnionType):  # X | None
            hint = next(a for a in get_args(hint) if a is not type(None))
            origin = get_origin(hint)
        if hint is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif origin is Literal:
            kwargs["choices"] = list(get_args(hint))
        elif origin is tuple:
            args = get_args(hint)
            kwargs["nargs"] = len(args)
            kwargs["type"] = args[0]
            kwargs["metavar"] = tuple(a.__name__.upper() for a in args)
        elif origin is list:
            kwargs["nargs"] = "*"
            kwargs["type"] = get_args(hint)[0]
        else:
            kwargs["type"] = hint
        if _shows_default(kwargs["help"], default, "action" in kwargs):
            kwargs["help"] += " (default: %(default)s)"
        parser.add_argument(_flag(f.name), dest=f.name, **kwargs)


def from_args(cls: type[C], args: argparse.Namespace) -> C:
    """Build the dataclass from parsed flags (tuples stay tuples)."""
    values = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.init and hasattr(args, f.name):
            v = getattr(args, f.name)
            values[f.name] = tuple(v) if isinstance(v, list) and "tuple" in str(f.type) else v
    return cls(**values)
