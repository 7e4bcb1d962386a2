"""What every command has: --version, -q/-v, a default (or "required") in the help of every
option, unit-named options whose old spellings still parse but are not shown, and
docs/commands.md equal to the tables rendered from the parsers."""

from __future__ import annotations

import argparse
import importlib.metadata
from collections.abc import Callable
from pathlib import Path

import pytest

from labeling.cli import label_parser
from labeling.export_cli import export_parser
from recorder.cli import check_parser, record_main, record_parser, recover_parser
from replay.cli import replay_parser
from replay.eval_cli import eval_parser
from replay.fill_cli import fill_parser
from replay.view_cli import view_parser
from schemas.cli import RENAMED, ArgumentParser, options_table, refresh_options_tables
from tests.support.replay import run_cli
from training.cli import train_parser

ROOT = Path(__file__).resolve().parents[2]
PARSERS: dict[str, Callable[[], argparse.ArgumentParser]] = {
    "vt-record": record_parser,
    "vt-check": check_parser,
    "vt-recover": recover_parser,
    "vt-label": label_parser,
    "vt-train": train_parser,
    "vt-replay": replay_parser,
    "vt-fill": fill_parser,
    "vt-view": view_parser,
    "vt-eval": eval_parser,
    "vt-export": export_parser,
}
VERSION = importlib.metadata.version("vt-liquid")


@pytest.mark.parametrize("prog", sorted(PARSERS))
def test_version_needs_no_other_option(prog: str, capsys: pytest.CaptureFixture[str]) -> None:
    parser = PARSERS[prog]()
    assert parser.prog == prog
    with pytest.raises(SystemExit) as info:
        parser.parse_args(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out == f"{prog} {VERSION}\n"


def test_version_of_the_installed_commands() -> None:
    for prog in ("vt-record", "vt-train"):  # a required option; a command that loads late
        res = run_cli(prog, "--version")
        assert (res.returncode, res.stdout, res.stderr) == (0, f"{prog} {VERSION}\n", "")


@pytest.mark.parametrize("prog", sorted(PARSERS))
def test_quiet_and_verbose_are_accepted(prog: str) -> None:
    parser = PARSERS[prog]()
    parser.format_help()  # -q/-v are added before help or parsing
    strings = parser._option_string_actions
    for flag in ("-q", "--quiet", "-v", "--verbose"):
        assert flag in strings, flag
    assert strings["-q"].dest == "quiet" and strings["-v"].dest == "verbose"


@pytest.mark.parametrize("prog", sorted(PARSERS))
def test_every_option_says_its_default_or_that_it_is_required(prog: str) -> None:
    parser = PARSERS[prog]()
    parser.format_help()  # -q/-v are added by then
    for action in parser._actions:
        if not action.option_strings or action.dest in ("help", argparse.SUPPRESS):
            continue
        text = (action.help or "").lower()
        assert "default" in text or "(required" in text, (prog, action.option_strings)


@pytest.mark.parametrize("prog", sorted(PARSERS))
def test_old_spellings_parse_but_help_shows_only_the_new(prog: str) -> None:
    parser = PARSERS[prog]()
    help_text = parser.format_help() + parser.format_usage()
    for old, new in RENAMED.items():
        action = parser._option_string_actions.get(old)
        if action is None:
            continue
        assert parser._option_string_actions[new] is action
        assert f"{old} " not in help_text and f"{old}]" not in help_text, (prog, old)
        assert new in help_text


def test_an_old_spelling_still_records(tmp_path: Path) -> None:
    argv = ["--out", str(tmp_path / "b"), "--hold", "0.2", "--volume", "20", "--grip-force"]
    assert record_main([*argv, "4", "-q"]) == 0
    assert sorted(p.name for p in (tmp_path / "b").glob("*.mcap")) == ["trial_0000.mcap"]


def test_a_parser_without_options_of_its_own_still_has_the_habits() -> None:
    parser = ArgumentParser(prog="vt-x", quiet_help="say less", verbose_help="say more")
    args = parser.parse_args(["-v"])
    assert (args.quiet, args.verbose) == (False, True)
    table = options_table(parser)
    assert "| `-q`, `--quiet` |  |  | off | say less |  |" in table
    assert "| `--version` |" in table


def test_the_commands_page_is_the_rendered_parsers() -> None:
    page = ROOT / "docs" / "commands.md"
    text = page.read_text(encoding="utf-8")
    assert refresh_options_tables(text) == text, (
        "docs/commands.md differs from the parsers; run .venv/bin/python -m schemas.cli "
        "docs/commands.md"
    )
    for name, factory in PARSERS.items():
        assert f"## {name}\n" in text and f"{factory.__module__}:{factory.__name__} -->" in text
