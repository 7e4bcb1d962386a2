"""What every command shares: one-line errors, exit codes, options generated from settings.

Exit codes: 0 success; 1 ran and found problems; 2 bad input or a failed device (one line on
stderr, never a traceback); 130 interrupted by Ctrl-C.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal, NoReturn

from schemas.errors import VtError
from schemas.settings import Setting, settings_of, strip_none

EXIT_OK = 0
EXIT_PROBLEMS = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


class ArgumentParser(argparse.ArgumentParser):
    """argparse with usage errors on one line and exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def run(
    prog: str,
    main: Callable[[Sequence[str] | None], int],
    argv: Sequence[str] | None,
    *,
    interrupted: str = "interrupted",
) -> int:
    """Run ``main(argv)``, turning our errors into one line on stderr and exit code 2;
    ``interrupted`` is the line printed after Ctrl-C (exit code 130)."""
    try:
        return main(argv)
    except VtError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"{prog}: {interrupted}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return EXIT_OK


def not_implemented(prog: str) -> int:
    print(f"{prog}: not implemented yet", file=sys.stderr)
    return EXIT_BAD_INPUT


# -- options generated from a settings dataclass ------------------------------------------------


def option_name(s: Setting) -> str:
    """The field's option: its ``option`` metadata, else ``--`` and the name with dashes."""
    return s.limits.option if s.limits.option is not None else "--" + s.name.replace("_", "-")


def option_help(s: Setting) -> str:
    """The field's help with its unit in brackets and its default (unless the text already
    says what the default is)."""
    text = s.help.replace("``", "").rstrip(".") + (f" [{s.limits.unit}]" if s.limits.unit else "")
    shown = s.default
    if "default" in text.lower() or shown is dataclasses.MISSING:
        return text.replace("%", "%%")
    if strip_none(s.kind) is bool:
        value = "off"  # a flag: given, it sets the other value
    elif shown is None:
        value = "none"
    else:
        value = f"{shown:g}" if isinstance(shown, float) else str(shown)
    return f"{text} (default {value})".replace("%", "%%")


def add_options(
    parser: argparse.ArgumentParser,
    cls: type,
    *,
    skip: Sequence[str] = (),
    defaults: Any = None,
) -> None:
    """One option per field of ``cls`` that has one (``dest`` = the field name), in field
    order. A bool field is a flag (``--x`` sets True; an option named ``--no-x`` sets False);
    ``Literal`` types and ``choices`` give argparse choices; an empty option name makes the
    field a positional argument. ``defaults`` (an instance) overrides the fields' defaults."""
    for s in settings_of(cls):
        if not s.limits.cli or s.name in skip:
            continue
        default = getattr(defaults, s.name) if defaults is not None else s.default
        kind = strip_none(s.kind)
        name = option_name(s)
        kwargs: dict[str, Any] = {"help": option_help(s)}
        if kind is bool:
            if name.startswith("--no-"):
                kwargs.update(action="store_const", const=False, default=default)
            else:
                kwargs.update(action="store_true")
        else:
            origin = typing.get_origin(kind)
            choices = s.limits.choices
            if origin is Literal:
                choices = typing.get_args(kind)
            kwargs["type"] = kind if kind in (int, float, Path) else str
            if choices is not None:
                kwargs["choices"] = choices
            if s.limits.metavar is not None:
                kwargs["metavar"] = s.limits.metavar
            if default is not dataclasses.MISSING:
                kwargs["default"] = default
            elif name:
                kwargs["required"] = True
        if not name:
            parser.add_argument(s.name, **kwargs)
        else:
            parser.add_argument(*s.limits.flags, name, dest=s.name, **kwargs)


def option_values(cls: type, args: argparse.Namespace, *, skip: Sequence[str] = ()) -> dict:
    """``{field: parsed value}`` for the options :func:`add_options` made for ``cls``."""
    return {
        s.name: getattr(args, s.name)
        for s in settings_of(cls)
        if s.limits.cli and s.name not in skip
    }
