"""One grammar across commands: an option has the same placeholder and unit in every command
that has it, a placeholder names one unit, ``--rerun`` alone opens a viewer everywhere, old
spellings parse, and usage shows the choices and the options a command needs."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import pytest

from recorder.view_server import RERUN_VIEWER
from replay.cli_common import view_target_fields
from schemas.cli import option_rows
from tests.cli.test_cli_habits import PARSERS

PER_COMMAND: dict[str, str] = {
    "`--out`": "what each command writes: a batch DIR, a DATASET, a RUN, an EST.mcap",
    "`--json`": "a summary (vt-replay, vt-fill) or a report (vt-eval)",
}
"""Options whose value is a different kind of thing in each command, as their placeholders say."""


def _rows() -> dict[str, dict[str, tuple[str, str]]]:
    """``{option: {command: (placeholder, unit)}}``."""
    out: dict[str, dict[str, tuple[str, str]]] = defaultdict(dict)
    for prog, make in PARSERS.items():
        for name, value, unit, *_ in option_rows(make()):
            out[name][prog] = (value, unit)
    return out


def test_an_option_has_one_placeholder_and_unit_in_every_command() -> None:
    differ = {
        name: by
        for name, by in _rows().items()
        if len(set(by.values())) > 1 and name not in PER_COMMAND
    }
    assert not differ, differ


def test_a_placeholder_names_one_unit() -> None:
    units: dict[str, set[str]] = defaultdict(set)
    for by in _rows().values():
        for value, unit in by.values():
            if value and "|" not in value:
                units[value].add(unit)
    assert {v: u for v, u in units.items() if len(u) > 1} == {}
    assert "SEED" in units and "S" in units and units["S"] == {"s"}


@pytest.mark.parametrize("prog", ["vt-record", "vt-replay", "vt-view"])
def test_rerun_alone_opens_a_viewer(prog: str, tmp_path: Path) -> None:
    parser = PARSERS[prog]()
    needed = {
        "vt-record": ["--out", str(tmp_path)],
        "vt-replay": ["log.mcap", "--model", "m.ckpt"],
        "vt-view": ["log.mcap"],
    }[prog]
    assert parser.parse_args([*needed, "--rerun"]).rerun == RERUN_VIEWER
    assert parser.parse_args([*needed, "--rerun", "x.rrd"]).rerun == "x.rrd"
    assert "--rerun [DEST]" in parser.format_usage()


def test_the_view_of_each_rerun_value() -> None:
    assert view_target_fields(RERUN_VIEWER, spawn=False, serve=False) == {
        "rrd": None,
        "url": None,
        "spawn": True,
        "serve": False,
    }
    url = "rerun+http://127.0.0.1:9876/proxy"
    assert view_target_fields(url, spawn=False, serve=False)["url"] == url
    assert view_target_fields("a.rrd", spawn=False, serve=False)["rrd"] == Path("a.rrd")


def test_old_spellings_of_renamed_options_still_parse(tmp_path: Path) -> None:
    train = PARSERS["vt-train"]()
    assert train.parse_args(["ds", "--out", "r", "--workers", "2"]).workers == 2
    assert train.parse_args(["ds", "--out", "r", "-j", "3"]).workers == 3
    assert train.parse_args(["ds", "--out", "r", "--jobs", "4"]).workers == 4
    fill = PARSERS["vt-fill"]()
    base = ["--model", "m.ckpt", "--out", str(tmp_path), "--target-ml", "80"]
    assert fill.parse_args([*base, "--min-latency", "0.1"]).min_latency_s == 0.1
    assert "--workers" not in train.format_help() and "--min-latency " not in fill.format_help()


def test_usage_shows_choices_and_what_a_command_needs() -> None:
    usage = " ".join(PARSERS["vt-train"]().format_usage().split())
    assert "[--modality {vision,tactile,fused,all}]" in usage
    assert "[--task {cls,reg,multi,all}]" in usage
    usage = " ".join(PARSERS["vt-fill"]().format_usage().split())
    assert " --target-ml ML " in usage and "[--target-ml" not in usage
    assert "[--trials N]" in usage
    help_text = " ".join(PARSERS["vt-fill"]().format_help().split())
    assert "(required for a new batch; --resume: the batch's)" in help_text
