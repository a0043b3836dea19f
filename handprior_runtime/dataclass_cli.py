"""Command-line flags built from a settings dataclass, so each default and help
text is written once, in the dataclass.

    add_fields(parser, TrainConfig)          # one --flag per field
    config = TrainConfig(**given(args, TrainConfig))

A field ``batch_size: int = field(default=64, metadata={"help": "..."})`` becomes
``--batch-size N`` with help "... (default: 64)". Flags default to "not given"
(:data:`argparse.SUPPRESS`), so :func:`given` returns only what the command line
set and the dataclass keeps its own defaults (and a caller can lay the given
values over another instance, e.g. a resumed run's saved config). Metadata
keys: ``help``; ``choices`` (otherwise a ``Literal``'s values); ``cli``: False to
leave the field off the command line.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from typing import Any, Callable, Literal, get_args, get_origin, get_type_hints


def add_fields(parser: argparse.ArgumentParser, cls: type, *, skip: tuple[str, ...] = (),
               help_of: Callable[[dataclasses.Field], str | None] | None = None) -> None:
    """Add one flag per field of dataclass ``cls`` (except ``skip`` and ``cli: False`` fields)."""
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.metadata.get("cli", True):
            continue
        kind, choices = _scalar(hints[f.name])
        choices = f.metadata.get("choices") or choices
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        text = f.metadata.get("help") or (help_of(f) if help_of else None) or ""
        flag = "--" + f.name.replace("_", "-")
        if kind is bool:
            parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS,
                                help=text if "default" in text else f"{text} (default: {'yes' if default else 'no'})")
            continue
        shown = ",".join(default) if isinstance(default, tuple) else default
        if "default" not in text:  # a help text may say what the default means; else show it
            text = f"{text} (default: {'none' if shown is None or shown == '' else shown})"
        metavar = None if choices else _METAVARS.get(kind, f.name.upper().replace("_", "-"))
        parser.add_argument(flag, dest=f.name, type=kind, choices=choices, default=argparse.SUPPRESS,
                            metavar=metavar, help=text)


def check_choice(name: str, value: Any, choices: tuple) -> None:
    """ValueError naming the field ``name`` unless ``value`` is one of ``choices``
    (a config's own check, for configs built without the command line)."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(choices)}, got {value!r}")


def given(args: argparse.Namespace, cls: type) -> dict[str, Any]:
    """The fields of ``cls`` that the command line set (see :func:`add_fields`)."""
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if hasattr(args, f.name)}


def comma_list(text: str) -> tuple[str, ...]:
    """'a, b,c' -> ('a', 'b', 'c'); '' or 'none' -> ()."""
    if text.strip().lower() in ("", "none"):
        return ()
    return tuple(part.strip() for part in text.split(",") if part.strip())


_METAVARS = {int: "N", float: "X", comma_list: "A,B,..."}


def _scalar(hint: Any) -> tuple[Callable[[str], Any], tuple | None]:
    """(the flag's value parser, its choices) for a field's type hint."""
    if get_origin(hint) in (typing.Union, types.UnionType):
        # ``int | None`` is an int flag; ``str | PriorConfig`` (a name, or an object
        # only Python can pass) is a str flag.
        members = [a for a in get_args(hint) if a is not type(None)]
        hint = next((a for a in members if a in (bool, int, float, str) or get_origin(a) is Literal), members[0])
    if get_origin(hint) is Literal:
        values = get_args(hint)
        return type(values[0]), values
    if get_origin(hint) is tuple:
        return comma_list, None
    if hint in (bool, int, float, str):
        return hint, None
    raise TypeError(f"no command-line form for a field of type {hint!r}")
