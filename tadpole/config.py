"""The one configuration system: each command's settings are a frozen dataclass, and tyro
(the library CleanRL uses) turns it into flags, parses them and builds the dataclass.

    config = parse(ServeConfig, ["--port", "0"], prog="tadpole serve")

Conventions of a config field, read by the one rule below:
- `metadata={"help": ...}`: the flag's --help text;
- `metadata={"positional": True}`: a positional argument (`train-toy-model DIR`);
- `metadata={"metavar": ...}`: the placeholder --help shows for its value.

`max_batch` is `--max-batch`; a bool is `--x` / `--no-x`; a tuple takes its N values; a
`Literal` lists its choices. Each default is stated once in --help: a None default, or a help
text that already says what an unset flag means ("unset: ...", "default: ..."), gets no
"(default: ...)" from tyro. `parse(..., default=saved)` parses over a saved config (resume,
a preset): a flag given wins, the rest keep the saved values. A bad value, an unknown flag or
a `__post_init__` ValueError is answered by tyro on stderr, naming the flag, exit status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import re
import sys
import types
import typing
from collections.abc import Sequence
from typing import Annotated, Any, Literal, TypeVar, get_args, get_origin

import tyro
from tyro.constructors import (
    MISSING_NONPROP,
    ConstructorRegistry,
    StructConstructorSpec,
    StructFieldSpec,
    StructTypeInfo,
)

C = TypeVar("C")

_SAYS_DEFAULT = re.compile(r"\bunset\b|\bdefault:|\(default")
"""A help text that already says what the flag is when it is not given."""

REGISTRY = ConstructorRegistry()
"""tyro's rules for tadpole's config dataclasses (one rule: `_config_fields`)."""


def parse(cls: type[C], argv: Sequence[str], *, prog: str, default: C | None = None) -> C:
    """The `cls` config of the command line `argv` (over `default`, if given). --help prints
    and exits 0; a bad flag or value exits 2 with one line on stderr, naming it."""
    # plain text: argparse-style help, no colour codes or box drawing (logs, CI, pipes)
    options = tyro._experimental_options
    options["backend"], options["ansi_codes"], options["utf8_boxes"] = "argparse", False, False
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            return tyro.cli(
                cls,
                args=list(argv),
                prog=prog,
                description=cls.__doc__,
                default=default if default is not None else MISSING_NONPROP,
                registry=REGISTRY,
            )
    except SystemExit as e:
        if e.code in (0, None):
            sys.stderr.write(captured.getvalue())
            raise
        sys.stderr.write(f"{prog}: {_one_line(captured.getvalue())} (see {prog} --help)\n")
        raise SystemExit(2) from None


def _one_line(box: str) -> str:
    """tyro's error box (a title, a rule, the message, a rule, a pointer to --help) as the
    message on one line."""
    parts: list[list[str]] = [[]]
    for line in box.splitlines():
        text = line.strip()
        if text and set(text) <= set("-─"):
            parts.append([])
        elif text:
            parts[-1].append(text)
    message = parts[1] if len(parts) > 1 and parts[1] else parts[0]
    text = " ".join(" ".join(message).split())
    return re.sub(r"^Error parsing [A-Z]\w*: ", "", text) or "bad arguments"  # __post_init__


def flag(name: str) -> str:
    """The flag of a config field: `max_batch` -> `--max-batch`."""
    return "--" + name.replace("_", "-")


def _metavar(hint: Any) -> str | None:
    """`INT` for `int | None`, `INT INT` for `tuple[int, int] | None` (tyro would say
    `{None}|INT`, `{None}|{INT INT}`); None: tyro's own."""
    if get_origin(hint) not in (typing.Union, types.UnionType):
        return None
    rest = [a for a in get_args(hint) if a is not type(None)]
    if len(rest) != 1:
        return None
    (inner,) = rest
    if get_origin(inner) is Literal:
        return "{" + ",".join(str(a) for a in get_args(inner)) + "}"
    if get_origin(inner) is tuple and all(isinstance(a, type) for a in get_args(inner)):
        return " ".join(a.__name__.upper() for a in get_args(inner))
    return inner.__name__.upper() if isinstance(inner, type) else None


@REGISTRY.struct_rule
def _config_fields(info: StructTypeInfo) -> StructConstructorSpec | None:
    """tadpole's config dataclasses: the fields, their help, their defaults (stated once)."""
    cls = info.type
    if not (dataclasses.is_dataclass(cls) and cls.__module__.startswith("tadpole.")):
        return None
    hints = typing.get_type_hints(cls, include_extras=True)
    saved = info.default if dataclasses.is_dataclass(info.default) else None
    specs = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        if saved is not None:
            default: Any = getattr(saved, f.name)
        elif f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = MISSING_NONPROP
        help_text = str(f.metadata.get("help", ""))
        says = default in (None, [], ()) or bool(_SAYS_DEFAULT.search(help_text))
        arg = tyro.conf.arg(
            help=help_text,
            help_behavior_hint="" if says else None,
            metavar=f.metadata.get("metavar") or _metavar(hints[f.name]),
        )
        hint: Any = Annotated[hints[f.name], arg]
        if f.metadata.get("positional"):
            hint = tyro.conf.Positional[hint]  # type: ignore[misc]
        specs.append(StructFieldSpec(name=f.name, type=hint, default=default, helptext=help_text))
    return StructConstructorSpec(instantiate=cls, fields=tuple(specs))


def apply_overrides(cfg: C, items: Sequence[str], what: str) -> C:
    """`["seed_steps=1000", "lr=3e-4", "noise_range=0.1,0.5"]` -> a copy of the dataclass
    `cfg` with those fields, each value read by tyro's parser for the field's type (a tuple's
    values are comma-separated). ValueError, one line, naming `what` and the item."""
    from tyro.constructors import PrimitiveConstructorSpec, PrimitiveTypeInfo

    hints = typing.get_type_hints(type(cfg))
    fields = {f.name for f in dataclasses.fields(cfg)}  # type: ignore[arg-type]
    values: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or key not in fields:
            raise ValueError(
                f"bad {what} override {item!r}: expected KEY=VALUE, KEY one of the "
                f"{type(cfg).__name__} fields"
            )
        spec = ConstructorRegistry.get_primitive_spec(PrimitiveTypeInfo.make(hints[key], set()))
        if not isinstance(spec, PrimitiveConstructorSpec):  # a nested config, say
            raise ValueError(f"bad {what} override {item!r}: {key} cannot be set as KEY=VALUE")
        parts = raw.split(",") if isinstance(spec.nargs, int) and spec.nargs > 1 else [raw]
        try:
            if isinstance(spec.nargs, int) and len(parts) != spec.nargs:
                raise ValueError(raw)
            values[key] = spec.instance_from_str(parts)
        except ValueError:
            kind = getattr(hints[key], "__name__", str(hints[key]))
            raise ValueError(f"bad {what} override {item!r}: {key} is a {kind}") from None
    return dataclasses.replace(cfg, **values)  # type: ignore[type-var]


class ArgumentParser(argparse.ArgumentParser):
    """The tool commands that carry no config dataclass (`score`, `explain`, `prompts`,
    `bench`, `scale`, the `tadpole` dispatcher): argparse with a one-line error."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")
