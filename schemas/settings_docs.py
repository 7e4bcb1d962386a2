"""Markdown tables of settings dataclasses, and the docs pages' tables kept equal to them.

:func:`settings_table` renders one dataclass (key, type, default, unit, range, meaning, from
the fields' :func:`schemas.settings.setting` metadata); :func:`refresh_doc_tables` regenerates
every marked table of a page. ``python -m schemas.settings_docs docs/PAGE.md`` rewrites a page;
the tests fail when a page's table differs from the code.
"""

from __future__ import annotations

import dataclasses
import importlib
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

from schemas.settings import Setting, Words, describe, quoted, settings_of

TABLE: Final = Words(
    simple={bool: "bool", int: "int", float: "float", str: "string", Path: "path"},
    choices=lambda values: " / ".join(f"`{quoted(c)}`" for c in values),
    many=lambda one: f"{one} or list",
    fixed=lambda n, one: f"{n} {one}s",
    word=lambda word: f'`"{word}"`',
)
"""Types as the docs tables write them: ``float``, ``"a" / "b"``, ``4 ints``, ..."""


def type_name(s: Setting) -> str:
    """The type column of a docs table."""
    return describe(s, TABLE)


def format_value(s: Setting, value: Any) -> str:
    """A value as the settings file writes it (``required`` for a missing default)."""
    if value is dataclasses.MISSING:
        return "required"
    if value is None:
        return f'`"{s.limits.none_word}"`' if s.limits.none_word is not None else "none"
    return f"`{_toml(value)}`"


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, tuple | list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def markdown(text: str) -> str:
    """A docstring's reST as markdown for a table cell: ``x`` and :role:`x` become `x`."""
    text = re.sub(r":\w+:`~?([^`]+)`", r"`\1`", text).replace("``", "`")
    return text.replace("|", "\\|")


def settings_table(
    cls: type, *, values: dict[str, Any] | None = None, only: Sequence[str] | None = None
) -> str:
    """A markdown table of ``cls``'s fields: key, type, default, unit, range, meaning.

    ``values`` (``{column: instance}``) replaces the default column by one column of values per
    instance (e.g. one per preset); ``only`` names the fields to show. Fields not read from
    settings files, and nested tables, are left out."""
    columns = list(values) if values is not None else ["default"]
    head = ["key", "type", *columns, "unit", "range", "meaning"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in settings_of(cls):
        if not s.limits.load or s.nested is not None or (only is not None and s.name not in only):
            continue
        if values is None:
            cells = [format_value(s, s.default)]
        else:
            cells = [format_value(s, getattr(v, s.name)) for v in values.values()]
        row = [f"`{s.name}`", type_name(s), *cells, s.limits.unit, s.limits.range_text()]
        row.append(markdown(s.help))
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


DOC_TABLE_START: Final = "<!-- settings-table "
DOC_TABLE_END: Final = "<!-- /settings-table -->"


def refresh_doc_tables(text: str) -> str:
    """``text`` (a markdown page) with every marked table regenerated from its dataclass.

    A table is marked ``<!-- settings-table module:Class -->`` ... ``<!-- /settings-table -->``;
    ``<!-- settings-table module:Class values=module:a,module:b -->`` renders one column per
    function ``a``, ``b`` returning an instance (e.g. the training presets); ``only=k1,k2`` shows
    those fields only."""
    out: list[str] = []
    rest = text
    while (start := rest.find(DOC_TABLE_START)) >= 0:
        head_end = rest.index("-->", start) + 3
        end = rest.index(DOC_TABLE_END, head_end)
        spec = rest[start + len(DOC_TABLE_START) : head_end - 3].split()
        module, name = spec[0].split(":")
        cls = getattr(importlib.import_module(module), name)
        values, only = None, None
        for option in spec[1:]:
            if option.startswith("only="):
                only = option.removeprefix("only=").split(",")
            if option.startswith("values="):
                values = {}
                for ref in option.removeprefix("values=").split(","):
                    mod, fn = ref.split(":")
                    values[fn] = getattr(importlib.import_module(mod), fn)()
        out.append(rest[:head_end] + "\n" + settings_table(cls, values=values, only=only) + "\n")
        rest = rest[end:]
    return "".join(out) + rest


if __name__ == "__main__":  # python -m schemas.settings docs/PAGE.md ...: rewrite the tables
    import sys

    for page in sys.argv[1:]:
        doc = Path(page)
        doc.write_text(refresh_doc_tables(doc.read_text(encoding="utf-8")), encoding="utf-8")
