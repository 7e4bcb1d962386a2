"""Messages use today's option spellings: no string of the packages (docstrings aside) names an
old spelling of :data:`schemas.cli.RENAMED`, which still parse but which help does not show."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from replay.fill_cli import fill_parser
from schemas.cli import RENAMED

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("schemas", "rigs", "recorder", "labeling", "training", "replay")
OLD = re.compile(r"(?<![\w-])(" + "|".join(map(re.escape, RENAMED)) + r")(?![\w-])")
"""An old spelling as a whole option: ``--target`` and ``--target ML``, not ``--target-ml``."""


def _docstrings(tree: ast.AST) -> set[int]:
    """The ids of the string constants that are docstrings (a string statement)."""
    return {
        id(node.value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)
    }


def old_spellings(source: str) -> list[tuple[int, str, str]]:
    """(line, old spelling, string) of each string constant (f-strings' literal parts too)
    naming an old spelling. A string that is only the option (``option="--volume"``, an
    ``add_argument`` name, :data:`RENAMED`'s keys) declares it and is not a message."""
    tree = ast.parse(source)
    docs = _docstrings(tree)
    found = []
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Constant) and isinstance(node.value, str)):
            continue
        if id(node) in docs or node.value in RENAMED:
            continue
        for m in OLD.finditer(node.value):
            found.append((node.lineno, m.group(1), node.value))
    return sorted(found)


def test_the_scan_finds_an_old_spelling_in_a_message() -> None:
    source = (
        'def f(x):\n    """--target is fine here."""\n'
        '    g(option="--target")\n'
        '    raise E(f"--target ML is required, got {x}")\n'
        '    h("--target-ml is today\'s", "--fill-to must lie", "(pass --volume)")\n'
    )
    assert [(line, old) for line, old, _ in old_spellings(source)] == [
        (4, "--target"),
        (5, "--fill-to"),
        (5, "--volume"),
    ]


@pytest.mark.parametrize("package", PACKAGES)
def test_no_message_names_an_old_spelling(package: str) -> None:
    found = [
        f"{path.relative_to(ROOT)}:{line}: {old} in {text[:80]!r} (say {RENAMED[old]})"
        for path in sorted((ROOT / package).rglob("*.py"))
        if not path.name.endswith("_pb2.py")
        for line, old, text in old_spellings(path.read_text(encoding="utf-8"))
    ]
    assert not found, "\n".join(found)


def test_vt_fill_counts_trials_and_still_takes_runs() -> None:
    parser = fill_parser()
    help_text = parser.format_help()
    assert "--trials N" in help_text and "--runs" not in help_text
    base = ["--model", "m.ckpt", "--out", "o", "--target-ml", "40"]
    assert parser.parse_args([*base, "--trials", "3"]).runs == 3
    assert parser.parse_args([*base, "--runs", "3"]).runs == 3
