"""The console scripts go through schemas.launch, which loads nothing heavy before it takes
Ctrl-C; ``python -m MODULE`` still runs each command."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from schemas import cli_exit, launch

ROOT = Path(__file__).resolve().parents[2]


def _scripts() -> dict[str, str]:
    with (ROOT / "pyproject.toml").open("rb") as f:
        return tomllib.load(f)["project"]["scripts"]


def test_every_console_script_is_a_launcher_of_its_command() -> None:
    scripts = _scripts()
    assert sorted(scripts) == sorted(launch.COMMANDS)
    for prog, target in scripts.items():
        assert target == f"schemas.launch:{prog.replace('-', '_')}", prog
        assert callable(getattr(launch, prog.replace("-", "_")))


@pytest.mark.parametrize("prog", sorted(launch.COMMANDS))
def test_every_entry_point_is_a_function_of_its_module(prog: str) -> None:
    module, _, name = launch.COMMANDS[prog].partition(":")
    __import__(module)
    assert callable(getattr(sys.modules[module], name))


def test_the_launcher_loads_nothing_before_it_takes_ctrl_c() -> None:
    """What the console script imports before the handler is in place: the launcher and the
    signal module (not typing, which alone would take longer than the rest)."""
    code = (
        "import re, sys; before = set(sys.modules); import schemas.launch; "
        "print(' '.join(sorted(set(sys.modules) - before)))"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert set(res.stdout.split()) <= {"schemas", "schemas.launch", "signal", "_signal"}


def test_the_launchers_exit_code_is_every_commands() -> None:
    assert launch.EXIT_INTERRUPTED == cli_exit.EXIT_INTERRUPTED


def _runnable_modules() -> list[str]:
    """The commands' modules with a ``__main__`` block (replay.fill_cli has none: vt-fill runs
    as its console script only)."""
    modules = {t.partition(":")[0] for t in launch.COMMANDS.values()}
    return sorted(
        m
        for m in modules
        if 'if __name__ == "__main__":' in (ROOT / (m.replace(".", "/") + ".py")).read_text()
    )


@pytest.mark.slow
@pytest.mark.parametrize("module", _runnable_modules())
def test_python_dash_m_still_runs_the_command(module: str) -> None:
    res = subprocess.run(
        [sys.executable, "-m", module, "--version"], capture_output=True, text=True, check=False
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("vt-"), res.stdout
