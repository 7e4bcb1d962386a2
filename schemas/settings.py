"""Settings: dataclass fields that carry their unit, range and meaning, and one loader.

A settings dataclass declares each field with :func:`setting` (a ``dataclasses.field`` whose
metadata holds the unit, the accepted range or choices and the help text). From the same fields:

- :func:`load_settings` validates a parsed TOML table (nested dataclasses are nested tables):
  types (``true`` is not a number, numbers are finite, lists have the declared length,
  ``Literal`` choices), ranges from the metadata, unknown keys (with a suggestion and the known
  keys). Every problem is one :class:`schemas.errors.ConfigError` line naming the file, the
  table and the key, and saying what would be accepted. :func:`read_toml` reads a file through
  :func:`schemas.files.read_regular`, so a FIFO or ``/dev/zero`` is refused unread.
- ``schemas.cli.add_options`` turns the fields into argparse options whose help shows the
  unit and the default.
- ``settings_table`` renders the fields as a markdown table (key, type, default, unit,
  range, meaning) in ``schemas.settings_docs``, which also rewrites the marked tables of a
  docs page from it (and a test checks that no page differs).

Help text: the ``help`` argument, else the field's attribute docstring (the string literal
under the field in the class body), read from the source once per class.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import inspect
import itertools
import math
import textwrap
import tomllib
import types
import typing
from collections.abc import Sequence
from functools import cache
from pathlib import Path
from typing import Any, Final, Literal, TypeVar

from schemas.errors import ConfigError
from schemas.files import CONFIG_FILE_LIMIT, FileReadError, read_regular

T = TypeVar("T")
_KEY: Final = "vt_setting"
_NONE_TYPE: Final = type(None)


@dataclasses.dataclass(frozen=True, slots=True)
class Limits:
    """What a setting accepts beyond its type: a range and/or a list of choices.

    ``low``/``high`` are inclusive bounds, ``above``/``below`` exclusive ones; each applies to
    every element of a list value."""

    unit: str = ""
    low: float | None = None
    high: float | None = None
    above: float | None = None
    below: float | None = None
    choices: tuple[Any, ...] | None = None
    help: str = ""
    none_word: str | None = None
    """TOML has no null: this word stands for None (e.g. ``"auto"``, ``"all"``)."""
    expect: str = ""
    """Replaces the generated description of the accepted type in messages."""
    example: str = ""
    """Shown with the message for a missing required key, e.g. ``port = "/dev/ttyUSB0"``."""
    nonblank: str = ""
    """A string that must not be empty or blank: the problem to report (``must name ...``)."""
    option: str | None = None
    """The command-line option of the field (default: ``--`` and the name with dashes)."""
    flags: tuple[str, ...] = ()
    """Further option strings (short forms such as ``-j``)."""
    metavar: str | None = None
    cli: bool = True
    """False: the field has no generated command-line option."""
    load: bool = True
    """False: the field is not read from a settings table (set by the code)."""

    def range_phrase(self) -> str:
        """``from 1 to 247``, ``at least 0``, ``above 0 and at most 1``, ..., or ``""``."""
        lo = self.low if self.low is not None else self.above
        hi = self.high if self.high is not None else self.below
        if self.low is not None and self.high is not None:
            return f"from {_num(self.low)} to {_num(self.high)}"
        parts = []
        if lo is not None:
            parts.append(f"{'at least' if self.low is not None else 'above'} {_num(lo)}")
        if hi is not None:
            parts.append(f"{'at most' if self.high is not None else 'below'} {_num(hi)}")
        return " and ".join(parts)

    def range_text(self) -> str:
        """The range as docs write it: ``1..247``, ``> 0``, ``[0, 1)``, ..., or ``""``."""
        lo = self.low if self.low is not None else self.above
        hi = self.high if self.high is not None else self.below
        if lo is None and hi is None:
            return ""
        if hi is None:
            return f"{'>=' if self.low is not None else '>'} {_num(lo)}"  # type: ignore[arg-type]
        if lo is None:
            return f"{'<=' if self.high is not None else '<'} {_num(hi)}"
        if self.low is not None and self.high is not None:
            return f"{_num(self.low)}..{_num(self.high)}"
        left = "[" if self.low is not None else "("
        right = "]" if self.high is not None else ")"
        return f"{left}{_num(lo)}, {_num(hi)}{right}"

    def admits(self, value: float) -> bool:
        return not (
            (self.low is not None and value < self.low)
            or (self.high is not None and value > self.high)
            or (self.above is not None and value <= self.above)
            or (self.below is not None and value >= self.below)
        )


def setting(
    default: Any = dataclasses.MISSING, *, factory: Any = dataclasses.MISSING, **limits: Any
) -> Any:
    """A dataclass field whose metadata holds its :class:`Limits` (the keywords: ``unit``,
    ``low``, ``high``, ``above``, ``below``, ``choices``, ``help``, ``none_word``, ...; a
    misspelt one is a TypeError when the class is defined).

    No ``default`` (and no ``factory``): a required key."""
    if limits.get("choices") is not None:
        limits["choices"] = tuple(limits["choices"])
    metadata = {_KEY: Limits(**limits)}
    if factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


@dataclasses.dataclass(frozen=True, slots=True)
class Setting:
    """One field of a settings dataclass, with its resolved type and limits."""

    name: str
    kind: Any
    limits: Limits
    default: Any
    """The default value, or ``dataclasses.MISSING`` for a required key."""
    help: str

    @property
    def required(self) -> bool:
        return self.default is dataclasses.MISSING

    @property
    def nested(self) -> type | None:
        """The dataclass of a nested table, else None."""
        kind = strip_none(self.kind)
        return kind if isinstance(kind, type) and dataclasses.is_dataclass(kind) else None


def settings_of(cls: Any) -> tuple[Setting, ...]:
    """The fields of a settings dataclass, in declaration order."""
    return _settings_of(cls)


@cache
def _settings_of(cls: type) -> tuple[Setting, ...]:
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    out = []
    for f in dataclasses.fields(cls):
        limits = f.metadata.get(_KEY, Limits())
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = dataclasses.MISSING
        text = limits.help or docs.get(f.name, "")
        out.append(Setting(f.name, hints[f.name], limits, default, text))
    return tuple(out)


@cache
def field_docs(cls: type) -> dict[str, str]:
    """``{field: attribute docstring}`` from the class body's source (empty without source)."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    body = ast.parse(source).body[0]
    docs: dict[str, str] = {}
    if isinstance(body, ast.ClassDef):
        stmts = body.body
        for stmt, after in itertools.pairwise(stmts):
            if (
                isinstance(stmt, ast.AnnAssign)
                and isinstance(stmt.target, ast.Name)
                and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)
            ):
                docs[stmt.target.id] = " ".join(after.value.value.split())
    return docs


# -- loading ------------------------------------------------------------------------------------


class _Mismatch(Exception):
    """A value is not of the type tried (another member of a union may take it)."""


def fail(source: str, table: str, key: str, problem: str, value: object = None) -> ConfigError:
    """The one-line error: ``SOURCE: [TABLE] KEY PROBLEM, got VALUE``."""
    got = "" if value is None else f", got {value!r}"
    where = f"[{table}] {key}" if table else key
    return ConfigError(f"{source}: {where} {problem}{got}")


def suggest(word: str, options: Sequence[str]) -> str:
    """``; did you mean 'X'?`` for the closest of ``options``, or ``""``."""
    close = difflib.get_close_matches(word, list(options), n=1)
    return f"; did you mean '{close[0]}'?" if close else ""


def load_settings(
    cls: type[T],
    data: Any,
    *,
    source: str,
    table: str = "",
    base: T | None = None,
    keys: Sequence[str] | None = None,
) -> T:
    """Validate one parsed table as ``cls``; missing keys take their defaults (or ``base``'s
    values). ``keys`` limits the table to those fields. Raises :class:`ConfigError`."""
    if not isinstance(data, dict):
        where = f"[{table}]" if table else "the settings"
        raise ConfigError(f"{source}: {where} must be a table, got {data!r}")
    known = [s for s in settings_of(cls) if s.limits.load and (keys is None or s.name in keys)]
    names = [s.name for s in known]
    for key in data:
        if key not in names:
            at = f"[{table}] " if table else ""
            raise ConfigError(
                f"{source}: {at}unknown key '{key}'{suggest(str(key), names)} "
                f"(known keys: {', '.join(sorted(names))})"
            )
    values: dict[str, Any] = {}
    for s in known:
        if s.name in data:
            values[s.name] = _value(s, data[s.name], source, table)
        elif s.required and base is None:
            hint = f" (e.g. {s.limits.example})" if s.limits.example else ""
            at = f"[{table}] " if table else ""
            raise ConfigError(f"{source}: {at}missing required key '{s.name}'{hint}")
    if base is not None:
        return dataclasses.replace(base, **values)  # type: ignore[type-var]
    return cls(**values)


def _value(s: Setting, value: Any, source: str, table: str) -> Any:
    nested = s.nested
    if nested is not None:
        sub = f"{table}.{s.name}" if table else s.name
        if not isinstance(value, dict):
            raise fail(source, table, s.name, f"must be a table ([{sub}])", value)
        return load_settings(nested, value, source=source, table=sub)
    if s.limits.none_word is not None and value == s.limits.none_word:
        return None
    try:
        out = _coerce(s.kind, value)
    except _Mismatch:
        rng = s.limits.range_phrase()
        accepted = describe(s)
        if rng and not s.limits.expect and s.limits.choices is None:
            accepted += f" {rng}" if rng.startswith("from") else f" ({rng})"
        raise fail(source, table, s.name, f"must be {accepted}", value) from None
    if s.limits.nonblank and isinstance(out, str) and not out.strip():
        raise fail(source, table, s.name, s.limits.nonblank, value)
    problem = check_limits(s, out)
    if problem:
        raise fail(source, table, s.name, problem, value)
    return out


def check_limits(s: Setting, value: Any) -> str:
    """What is wrong with an already typed value (``must be ...``), or ``""``."""
    lim = s.limits
    if value is None:
        return ""
    if lim.choices is not None and value not in lim.choices:
        return f"must be one of {', '.join(quoted(c) for c in lim.choices)}"
    numbers = value if isinstance(value, tuple) else (value,)
    for v in numbers:
        if isinstance(v, int | float) and not isinstance(v, bool) and not lim.admits(v):
            return f"must be {lim.range_phrase()}"
    return ""


def _coerce(kind: Any, value: Any) -> Any:
    """``value`` as ``kind`` (ints accepted for floats, lists for tuples), or raise _Mismatch."""
    origin = typing.get_origin(kind)
    if kind is Any:
        return value
    if kind is bool:
        if isinstance(value, bool):
            return value
    elif kind is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif kind is float:
        if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
            return float(value)
    elif kind is str:
        if isinstance(value, str):
            return value
    elif kind is Path:
        if isinstance(value, str | Path):
            return Path(value)
    elif origin is Literal:
        if value in typing.get_args(kind) and not isinstance(value, bool):
            return value
    elif origin is tuple:
        args = typing.get_args(kind)
        if len(args) == 2 and args[1] is Ellipsis:
            items = value if isinstance(value, list | tuple) else [value]
            return tuple(_coerce(args[0], v) for v in items)
        if isinstance(value, list | tuple) and len(value) == len(args):
            return tuple(_coerce(a, v) for a, v in zip(args, value, strict=True))
    elif origin is dict:
        if isinstance(value, dict):
            return dict(value)
    elif origin in (typing.Union, types.UnionType):
        if value is None and _NONE_TYPE in typing.get_args(kind):
            return None
        for member in typing.get_args(kind):
            if member is _NONE_TYPE:
                continue
            try:
                return _coerce(member, value)
            except _Mismatch:
                continue
    raise _Mismatch


@dataclasses.dataclass(frozen=True, slots=True)
class Words:
    """How types are written: in messages (:data:`PROSE`) or in docs tables (``TABLE``)."""

    simple: dict[Any, str]
    choices: Any
    """``(values) -> text``."""
    many: Any
    """``(one element's text) -> text`` for a list of any length (or one value)."""
    fixed: Any
    """``(length, one element's text) -> text``."""
    word: Any
    """``(none_word) -> text``."""


def _plural(phrase: str) -> str:
    return {"a whole number": "whole numbers", "a number": "numbers"}.get(phrase, "values")


PROSE: Final = Words(
    simple={
        bool: "true or false",
        int: "a whole number",
        float: "a number",
        str: "a string (in quotes)",
        Path: "a string (in quotes)",
    },
    choices=lambda values: "one of " + ", ".join(quoted(c) for c in values),
    many=lambda one: f"{one} or a list of {_plural(one)}",
    fixed=lambda n, one: f"a list of {n} {_plural(one)}",
    word=lambda word: f'"{word}"',
)


def describe(s: Setting, words: Words = PROSE) -> str:
    """What the key accepts: ``a number``, ``one of "a", "b"``, ``"auto" or a number``, ...
    (``words`` = :data:`PROSE`: as messages say it, where ``expect`` replaces it)."""
    if s.limits.expect and words is PROSE:
        return s.limits.expect
    if s.limits.choices is not None:
        text = words.choices(s.limits.choices)
    else:
        text = kind_text(s.kind, words)
    if s.limits.none_word is not None:
        text = f"{words.word(s.limits.none_word)} or {text}"
    return text


def kind_text(kind: Any, words: Words) -> str:
    """A type annotation in ``words``."""
    origin = typing.get_origin(kind)
    if kind in words.simple:
        return words.simple[kind]
    if origin is Literal:
        return str(words.choices(typing.get_args(kind)))
    if origin is tuple:
        args = typing.get_args(kind)
        if len(args) == 2 and args[1] is Ellipsis:
            return str(words.many(kind_text(args[0], words)))
        return str(words.fixed(len(args), kind_text(args[0], words)))
    if origin in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(kind) if a is not _NONE_TYPE]
        return " or ".join(kind_text(a, words) for a in members)
    return "a table" if origin is dict else getattr(kind, "__name__", str(kind))


def strip_none(kind: Any) -> Any:
    """``X`` for ``X | None``, else ``kind`` unchanged."""
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(kind) if a is not _NONE_TYPE]
        if len(members) == 1:
            return members[0]
    return kind


def quoted(value: Any) -> str:
    """A choice as a settings file writes it (strings in double quotes)."""
    return f'"{value}"' if isinstance(value, str) else str(value)


def _num(value: float) -> str:
    """A bound as people write it: ``12000000``, ``0.05``, ``1e-06``."""
    if float(value).is_integer() and abs(value) < 1e15:
        return str(int(value))
    return f"{value:g}"


# -- files --------------------------------------------------------------------------------------


def parse_toml(text: str, *, source: str) -> dict[str, Any]:
    """``text`` as a TOML document; a syntax error is one line naming ``source``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None


def read_toml(path: str | Path, *, what: str, source: str | None = None) -> dict[str, Any]:
    """Read a TOML settings file: a regular file of at most ``CONFIG_FILE_LIMIT`` bytes.

    ``what`` names the kind of file (``rig config``); ``source`` how messages name the file
    (default: the path)."""
    path = Path(path)
    label = str(path) if source is None else source
    if not path.exists() and not path.is_symlink():
        raise ConfigError(f"{label}: no such {what} file")
    try:
        text = read_regular(path, limit=CONFIG_FILE_LIMIT, what=what).decode("utf-8")
    except FileReadError as exc:
        raise ConfigError(f"{label}: cannot read {what}: {exc.detail}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{label}: cannot read {what}: {exc}") from None
    return parse_toml(text, source=label)
