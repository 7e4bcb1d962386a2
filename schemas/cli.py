"""What every command shares: one-line errors, exit codes, options generated from settings.

Exit codes: 0 success; 1 ran and found problems; 2 bad input or a failed device (one line on
stderr, never a traceback); 130 interrupted by Ctrl-C.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import importlib.metadata
import re
import signal
import sys
import time
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Final, Literal, NoReturn

from schemas.cli_exit import EXIT_BAD_INPUT as EXIT_BAD_INPUT
from schemas.cli_exit import EXIT_INTERRUPTED as EXIT_INTERRUPTED
from schemas.cli_exit import EXIT_OK as EXIT_OK
from schemas.cli_exit import EXIT_PROBLEMS as EXIT_PROBLEMS
from schemas.cli_exit import Ending, end_process, exit_status
from schemas.errors import VtError
from schemas.settings import Setting, settings_of, strip_none

PACKAGE: Final = "vt-liquid"
"""The distribution whose installed version ``--version`` prints."""

RENAMED: Final[dict[str, str]] = {
    "--volume": "--volume-ml",
    "--start-ml": "--volume-ml",
    "--fill-to": "--fill-to-ml",
    "--flow": "--flow-ml-s",
    "--grip-force": "--grip-force-n",
    "--hold": "--hold-s",
    "--flush-interval": "--flush-interval-s",
    "--target": "--target-ml",
    "--output": "--out",
    "--runs": "--trials",
    "--workers": "--jobs",
    "--min-latency": "--min-latency-s",
}
"""Old option spellings and their names in the one scheme (a quantity's option ends in its
unit). :func:`add_options` gives a renamed field both; the old one still parses, so scripts
keep working, but help, usage and docs/commands.md show only the new one. ``--runs`` is
vt-fill's old count of fills: ``--trials`` counts a batch's trials in every command;
``--workers`` vt-train's old count of worker processes, ``-j/--jobs`` in every command."""

QUIET_HELP: Final = "print only errors and the final result (no progress lines)"
VERBOSE_HELP: Final = "print more detail"


def package_version() -> str:
    """The installed vt-liquid version ("unknown" when run from a tree never installed)."""
    try:
        return importlib.metadata.version(PACKAGE)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def shown_option_strings(action: argparse.Action) -> list[str]:
    """An option's spellings without its hidden old ones (:data:`RENAMED`)."""
    strings = action.option_strings
    return [o for o in strings if not (o in RENAMED and RENAMED[o] in strings)]


REQUIRED_SHOWN: Final = "vt_required_shown"
"""The attribute :func:`show_required` sets on an option that a command needs in all but one
case (vt-fill's ``--target-ml``, which ``--resume`` takes from the batch): argparse cannot
require it, but usage shows it as required."""


def show_required(parser: argparse.ArgumentParser, dest: str) -> None:
    """Usage shows the option of ``dest`` without brackets (:data:`REQUIRED_SHOWN`); its help
    says when it is needed ("(required for ...)")."""
    for action in parser._actions:
        if action.dest == dest:
            setattr(action, REQUIRED_SHOWN, True)


class HelpFormatter(argparse.HelpFormatter):
    """argparse's help, without the old spellings of renamed options; options marked with
    :func:`show_required` show in usage as required."""

    def _format_usage(self, usage: Any, actions: Any, groups: Any, prefix: Any) -> str:
        marked = [a for a in actions if getattr(a, REQUIRED_SHOWN, False) and not a.required]
        for action in marked:
            action.required = True
        try:
            return super()._format_usage(usage, actions, groups, prefix)
        finally:
            for action in marked:
                action.required = False

    def _format_action_invocation(self, action: argparse.Action) -> str:
        shown = shown_option_strings(action)
        if shown == action.option_strings:
            return super()._format_action_invocation(action)
        copy = argparse.Action(shown, action.dest, nargs=action.nargs, metavar=action.metavar)
        return super()._format_action_invocation(copy)


class _VersionAction(argparse.Action):
    """``--version``: ``vt-<cmd> <version>`` on stdout, exit 0, before any required option is
    looked for (the installed version is read only when asked)."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: Any) -> None:
        kwargs.update(nargs=0, default=argparse.SUPPRESS)
        super().__init__(option_strings, dest=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, *_: Any) -> None:
        parser._print_message(f"{parser.prog} {package_version()}\n", sys.stdout)
        parser.exit(EXIT_OK)


class ArgumentParser(argparse.ArgumentParser):
    """argparse with what every command has: usage errors on one line and exit code 2,
    ``--version``, and ``-q/--quiet`` / ``-v/--verbose`` (``quiet`` and ``verbose`` in the
    parsed arguments; ``quiet_help`` / ``verbose_help`` say what they change for the command).
    A command whose options already hold ``-q`` (a settings field) keeps its own."""

    def __init__(
        self,
        *args: Any,
        quiet_help: str = QUIET_HELP,
        verbose_help: str = VERBOSE_HELP,
        **kwargs: Any,
    ) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)
        self._verbosity_help = (quiet_help, verbose_help)
        self._verbosity_added = False
        self.add_argument(
            "--version", action=_VersionAction, help="print the command's version and exit"
        )

    def add_verbosity(self) -> None:
        """Add ``-q`` / ``-v`` (after the command's own options; once). Called before parsing
        and formatting help, so that a command's own ``-q`` field comes first."""
        if self._verbosity_added:
            return
        self._verbosity_added = True
        quiet_help, verbose_help = self._verbosity_help
        taken = self._option_string_actions
        if "-q" not in taken and "--quiet" not in taken:
            self.add_argument(
                "-q", "--quiet", action="store_true", help=f"{quiet_help} (default off)"
            )
        if "-v" not in taken and "--verbose" not in taken:
            self.add_argument(
                "-v", "--verbose", action="store_true", help=f"{verbose_help} (default off)"
            )

    def parse_known_args(self, args: Any = None, namespace: Any = None) -> Any:
        self.add_verbosity()
        return super().parse_known_args(args, namespace)

    def format_help(self) -> str:
        self.add_verbosity()
        return super().format_help()

    def format_usage(self) -> str:
        self.add_verbosity()
        return super().format_usage()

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
    ``interrupted`` is the line printed after Ctrl-C (exit code 130) until ``main`` returns,
    after which a Ctrl-C says the command had finished (:meth:`schemas.cli_exit.Ending.finished`).

    ``argv`` None is the process's own command line (a console script, ``python -m``): the
    call then ends the process (:mod:`schemas.cli_exit`), so that a Ctrl-C at any moment until
    it is gone is exit 130 and one line, and a process started with SIGINT ignored (a
    background job of a shell without job control) gets Python's Ctrl-C handler, as the batch
    commands always gave it one (:func:`recorder.batch_folder.sigint_stops`). A list ``argv``
    is a call from a program (tests, the demo), which owns its process: the exit code is
    returned, and argparse's SystemExit goes through."""
    if argv is not None:
        return _outcome(prog, main, argv, interrupted)
    ending = Ending(f"{prog}: {interrupted}", prog=prog)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        try:
            code = _outcome(prog, main, None, interrupted, ending)
        except SystemExit as exc:  # --help, --version, usage errors (argparse)
            code = exit_status(exc)
        ending.finished(code)
        signal.signal(signal.SIGINT, ending.on_sigint)
    except KeyboardInterrupt:  # a second Ctrl-C as the first was reported, or one at the return
        signal.signal(signal.SIGINT, ending.on_sigint)
        ending.code = ending.interrupted()
    end_process(ending)


def _outcome(
    prog: str,
    main: Callable[[Sequence[str] | None], int],
    argv: Sequence[str] | None,
    interrupted: str,
    ending: Ending | None = None,
) -> int:
    try:
        return main(argv)
    except VtError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        if ending is not None:
            return ending.interrupted()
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


def shown_option_name(s: Setting) -> str:
    """The field's option as help shows it: the new spelling of a renamed one (:data:`RENAMED`)."""
    name = option_name(s)
    return RENAMED.get(name, name)


def shown_option_of(cls: Any, name: str) -> str:
    """The option of the settings dataclass ``cls``'s field ``name`` as help shows it
    (:func:`shown_option_name`); KeyError for a field it lacks."""
    for s in settings_of(cls):
        if s.name == name:
            return shown_option_name(s)
    raise KeyError(f"{cls.__name__} has no field {name!r}")


def option_help(s: Setting) -> str:
    """The field's help with its unit in brackets and its default (unless the text already
    says what the default is)."""
    text = s.help.replace("``", "").rstrip(".") + (f" [{s.limits.unit}]" if s.limits.unit else "")
    shown = s.default
    if shown is dataclasses.MISSING:
        return (text + ("" if not option_name(s) else " (required)")).replace("%", "%%")
    if "default" in text.lower() or "(required" in text:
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
        elif typing.get_origin(kind) is tuple:  # tuple[X, ...]: the option once per value
            item = typing.get_args(kind)[0]
            kwargs.update(action="append", type=item if item in (int, float, Path) else str)
            if s.limits.metavar is not None:
                kwargs["metavar"] = s.limits.metavar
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
            # the new spelling first: usage and error messages show the first one
            names = (RENAMED[name], name) if name in RENAMED else (name,)
            parser.add_argument(*s.limits.flags, *names, dest=s.name, **kwargs)


def option_values(cls: type, args: argparse.Namespace, *, skip: Sequence[str] = ()) -> dict:
    """``{field: parsed value}`` for the options :func:`add_options` made for ``cls``."""
    values = {
        s.name: getattr(args, s.name)
        for s in settings_of(cls)
        if s.limits.cli and s.name not in skip
    }
    for s in settings_of(cls):  # an option given once per value: its values, () when not given
        if s.name in values and typing.get_origin(strip_none(s.kind)) is tuple:
            values[s.name] = tuple(values[s.name] or ())
    return values


# -- the options tables of docs/commands.md, rendered from the parsers -------------------------

OPTIONS_TABLE_START: Final = "<!-- options-table "
OPTIONS_TABLE_END: Final = "<!-- /options-table -->"
_UNIT = re.compile(r" \[([^\]]+)\]")
_DEFAULT = re.compile(r"\s*\(default:? ([^()]*)\)")
_REQUIRED = re.compile(r"\s*\((required[^()]*)\)")


def _cell(text: str) -> str:
    return " ".join(text.replace("%%", "%").replace("|", "\\|").split())


def option_rows(parser: argparse.ArgumentParser) -> list[tuple[str, str, str, str, str, str]]:
    """One row per option of ``parser`` as its help shows it: (option, value, unit, default,
    meaning, old spellings still accepted). The unit is the help's ``[unit]``, the default its
    ``(default ...)`` (else "required", "off" for a flag, or the parsed default)."""
    if isinstance(parser, ArgumentParser):  # before help shows them, -q/-v are added
        parser.add_verbosity()
    rows = []
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction) or action.help == argparse.SUPPRESS:
            continue
        text = action.help or ""
        shown = shown_option_strings(action)
        hidden = [o for o in action.option_strings if o not in shown]
        name = ", ".join(f"`{o}`" for o in shown) if shown else f"`{action.metavar or action.dest}`"
        if action.choices is not None:
            value = "|".join(str(c) for c in action.choices)
        elif action.nargs == 0 or not action.option_strings:
            value = ""
        else:
            value = str(action.metavar or action.dest.upper())
        unit = m.group(1) if (m := _UNIT.search(text)) else ""
        text = _UNIT.sub("", text)
        if m := _DEFAULT.search(text):
            default, text = m.group(1), _DEFAULT.sub("", text, count=1)
        elif m := _REQUIRED.search(text):
            default, text = m.group(1), _REQUIRED.sub("", text, count=1)
        elif action.required and action.option_strings:
            default = "required"
        elif not action.option_strings or isinstance(action, _VersionAction):
            default = ""
        elif action.nargs == 0:
            default = "off"
        else:
            default = "none" if action.default is None else str(action.default)
        old = ", ".join(f"`{o}`" for o in hidden)
        rows.append((name, _cell(value), unit, _cell(default), _cell(text), old))
    return rows


def options_table(parser: argparse.ArgumentParser) -> str:
    """``parser``'s options as a markdown table (:func:`option_rows`)."""
    lines = [
        "| option | value | unit | default | meaning | old spelling (still accepted) |",
        "|---|---|---|---|---|---|",
    ]
    for row in option_rows(parser):
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def refresh_options_tables(text: str) -> str:
    """``text`` (a markdown page) with every marked table rendered again from its parser:
    ``<!-- options-table module:function -->`` ... ``<!-- /options-table -->``, where
    ``function()`` returns the command's parser."""
    out: list[str] = []
    rest = text
    while (start := rest.find(OPTIONS_TABLE_START)) >= 0:
        head_end = rest.index("-->", start) + 3
        end = rest.index(OPTIONS_TABLE_END, head_end)
        module, name = rest[start + len(OPTIONS_TABLE_START) : head_end - 3].strip().split(":")
        parser = getattr(importlib.import_module(module), name)()
        out.append(rest[:head_end] + "\n" + options_table(parser) + "\n")
        rest = rest[end:]
    return "".join(out) + rest


if __name__ == "__main__":  # python -m schemas.cli docs/commands.md: rewrite its tables
    # the commands' parsers are schemas.cli's classes, not this __main__ module's
    from schemas.cli import refresh_options_tables as refresh

    for page in sys.argv[1:]:
        doc = Path(page)
        doc.write_text(refresh(doc.read_text(encoding="utf-8")), encoding="utf-8")


def format_duration(seconds: float) -> str:
    """``42s``, ``3m05s``, ``2h07m``: short enough for a progress line."""
    s = max(round(seconds), 0)
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


class CountProgress:
    """``[n/N]`` and the time left of a job of ``N`` like items (trials, fills), for the line a
    command prints as each one finishes: the ETA extrapolates the seconds per finished item."""

    def __init__(self, total: int, *, clock: Callable[[], float] = time.perf_counter) -> None:
        self.total = total
        self.clock = clock
        self.start = clock()
        self.done = 0

    def finished(self) -> None:
        self.done += 1

    def prefix(self) -> str:
        return f"[{self.done}/{self.total}]"

    def elapsed_s(self) -> float:
        return max(self.clock() - self.start, 1e-9)

    def eta(self) -> str:
        left = self.elapsed_s() / max(self.done, 1) * (self.total - self.done)
        return f"ETA {format_duration(left)}"
