"""The one settings mechanism: fields with metadata, the loader's one-line errors, generated
options and tables, and the docs pages' tables kept equal to the code."""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from schemas.cli import ArgumentParser, add_options, option_values
from schemas.errors import ConfigError
from schemas.settings import load_settings, read_toml, setting
from schemas.settings_docs import refresh_doc_tables, settings_table

ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True, slots=True)
class Nozzle:
    height_mm: float = setting(200.0, unit="mm", above=0)
    """Tip above the table."""


@dataclass(frozen=True, slots=True)
class Example:
    port: str = setting(example='port = "/dev/ttyUSB0"', help="serial device")
    rate_hz: float = setting(10.0, unit="Hz", low=0.1, high=100.0)
    """Stream rate."""
    count: int = setting(3, low=1, high=9, option="--count-of", flags=("-c",), metavar="N")
    mode: Literal["fast", "slow"] = setting("fast", help="how to go")
    parity: str = setting("N", choices=("N", "E", "O"))
    exposure: float | None = setting(None, none_word="auto", help="exposure")
    gains: tuple[float, ...] = setting((1.0,), above=0)
    colour: tuple[int, int, int] = setting((1, 2, 3), low=0, high=255)
    loop: bool = setting(False, help="loop the file")
    final: bool = setting(True, option="--no-final", help="skip the final pass")
    nozzle: Nozzle = field(default_factory=Nozzle)


def _load(data: dict) -> Example:
    return load_settings(Example, {"port": "/dev/x", **data}, source="ex.toml", table="ex")


def test_defaults_types_and_nested_tables() -> None:
    cfg = _load({"rate_hz": 20, "gains": 2, "colour": [4, 5, 6], "nozzle": {"height_mm": 150}})
    assert cfg.rate_hz == 20.0 and isinstance(cfg.rate_hz, float)
    assert cfg.gains == (2.0,) and cfg.colour == (4, 5, 6) and cfg.nozzle.height_mm == 150.0
    assert _load({"exposure": "auto"}).exposure is None
    assert _load({"exposure": 3}).exposure == 3.0
    assert _load({}) == Example(port="/dev/x")


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"rate_hz": True}, "[ex] rate_hz must be a number from 0.1 to 100, got True"),
        ({"rate_hz": float("inf")}, "[ex] rate_hz must be a number from 0.1 to 100, got inf"),
        ({"rate_hz": 0}, "[ex] rate_hz must be from 0.1 to 100, got 0"),
        ({"count": 2.5}, "[ex] count must be a whole number from 1 to 9, got 2.5"),
        ({"count": False}, "[ex] count must be a whole number from 1 to 9, got False"),
        ({"mode": "warp"}, '[ex] mode must be one of "fast", "slow", got \'warp\''),
        ({"parity": "X"}, '[ex] parity must be one of "N", "E", "O", got \'X\''),
        ({"exposure": "dark"}, "[ex] exposure must be \"auto\" or a number, got 'dark'"),
        ({"gains": [1, 0]}, "[ex] gains must be above 0, got [1, 0]"),
        ({"gains": ["a"]}, "[ex] gains must be a number or a list of numbers (above 0)"),
        ({"colour": [1, 2]}, "[ex] colour must be a list of 3 whole numbers from 0 to 255"),
        ({"colour": [1, 2, 300]}, "[ex] colour must be from 0 to 255, got [1, 2, 300]"),
        ({"loop": 1}, "[ex] loop must be true or false, got 1"),
        ({"nozzle": 3}, "[ex] nozzle must be a table ([ex.nozzle]), got 3"),
        ({"nozzle": {"height_mm": 0}}, "[ex.nozzle] height_mm must be above 0, got 0"),
        ({"rat_hz": 1}, "[ex] unknown key 'rat_hz'; did you mean 'rate_hz'? (known keys: "),
    ],
)
def test_every_problem_is_one_line_naming_file_table_and_key(data: dict, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        _load(data)
    text = str(info.value)
    assert text.startswith("ex.toml: " + message), text
    assert "\n" not in text


def test_a_missing_required_key_shows_an_example() -> None:
    with pytest.raises(ConfigError, match=r"^s: \[ex\] missing required key 'port' \(e\.g\. port"):
        load_settings(Example, {}, source="s", table="ex")


def test_base_values_stand_in_for_missing_keys() -> None:
    base = Example(port="/dev/y", count=7)
    cfg = load_settings(Example, {"rate_hz": 50}, source="s", base=base)
    assert (cfg.port, cfg.count, cfg.rate_hz) == ("/dev/y", 7, 50.0)


def test_read_toml_refuses_what_is_not_a_regular_file(tmp_path: Path) -> None:
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    with pytest.raises(ConfigError, match=r"fifo\.toml: cannot read ex config: is a FIFO"):
        read_toml(fifo, what="ex config")
    zero = tmp_path / "zero.toml"
    zero.symlink_to("/dev/zero")
    with pytest.raises(ConfigError, match=r"is a character device"):
        read_toml(zero, what="ex config")
    with pytest.raises(ConfigError, match=r"no such ex config file"):
        read_toml(tmp_path / "absent.toml", what="ex config")
    bad = tmp_path / "bad.toml"
    bad.write_text("[ex\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        read_toml(bad, what="ex config")


def test_generated_options_keep_names_defaults_and_show_them(
    capsys: pytest.CaptureFixture[str],
) -> None:
    parser = ArgumentParser(prog="ex")
    add_options(parser, Example, skip=("nozzle", "gains", "colour"))
    args = parser.parse_args(["--port", "p", "-c", "4", "--mode", "slow", "--no-final"])
    values = option_values(Example, args, skip=("nozzle", "gains", "colour"))
    assert values["count"] == 4 and values["mode"] == "slow" and values["final"] is False
    assert values["rate_hz"] == 10.0 and values["loop"] is False
    with pytest.raises(SystemExit):
        parser.parse_args(["--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "Stream rate [Hz] (default 10)" in out
    assert "-c N, --count-of N" in out and "(default 3)" in out
    assert "how to go (default fast)" in out and "{fast,slow}" in out
    assert "exposure (default none)" in out and "loop the file (default off)" in out


def test_a_required_field_is_a_required_option() -> None:
    parser = argparse.ArgumentParser(prog="ex", exit_on_error=False)
    add_options(parser, Example, skip=("nozzle", "gains", "colour"))
    with pytest.raises(SystemExit):
        parser.parse_args([])


def test_the_table_lists_key_type_default_unit_range_meaning() -> None:
    table = settings_table(Example).splitlines()
    assert table[0] == "| key | type | default | unit | range | meaning |"
    assert "| `port` | string | required |  |  | serial device |" in table
    assert "| `rate_hz` | float | `10.0` | Hz | 0.1..100 | Stream rate. |" in table
    assert '| `exposure` | `"auto"` or float | `"auto"` |  |  | exposure |' in table
    assert "| `gains` | float or list | `[1.0]` |  | > 0 |  |" in table


def test_every_docs_table_of_settings_is_the_rendered_code() -> None:
    pages = sorted((ROOT / "docs").glob("*.md"))
    marked = [p for p in pages if "<!-- settings-table " in p.read_text(encoding="utf-8")]
    assert {p.name for p in marked} >= {"hardware.md", "training.md"}
    for page in marked:
        text = page.read_text(encoding="utf-8")
        assert refresh_doc_tables(text) == text, (
            f"{page.name} differs from the code: python -m schemas.settings_docs docs/{page.name}"
        )


def test_a_drifted_docs_table_fails_the_check() -> None:
    text = (ROOT / "docs" / "training.md").read_text(encoding="utf-8")
    drifted = text.replace("| `epochs` | int | `100` | `8` |", "| `epochs` | int | `90` | `8` |")
    assert drifted != text and refresh_doc_tables(drifted) == text
