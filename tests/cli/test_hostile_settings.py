"""Settings files that are not regular files (a FIFO, /dev/zero, a folder) are refused with one
line and exit 2 before anything reads them: rig configs, sim configs, training presets."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from recorder.cli import record_main
from replay.cli import fill_main
from tests.support.errors import make_dev_zero_link, make_directory, make_fifo
from training.cli import main as train_main

KINDS: dict[str, Callable[[Path], None]] = {
    "fifo": make_fifo,
    "symlink_to_dev_zero": make_dev_zero_link,
    "folder": make_directory,
}


def _commands(tmp: Path, settings: Path) -> dict[str, list[str]]:
    return {
        "vt-record --config (sim)": ["--rig", "sim", "--config", str(settings), "--out", str(tmp / "o")],
        "vt-record --config (hardware)": ["--rig", "hardware", "--config", str(settings), "--out", str(tmp / "o")],
        "vt-fill --config": ["--rig", "sim", "--config", str(settings), "--model", str(tmp / "m.ckpt"),
                             "--target", "80", "--out", str(tmp / "f")],
        "vt-train --preset": [str(tmp / "dataset"), "--out", str(tmp / "run"), "--preset", str(settings)],
    }  # fmt: skip


MAINS = {"vt-record": record_main, "vt-fill": fill_main, "vt-train": train_main}


@pytest.mark.parametrize("kind", sorted(KINDS))
@pytest.mark.parametrize(
    "command",
    ["vt-record --config (sim)", "vt-record --config (hardware)", "vt-fill --config", "vt-train --preset"],
)  # fmt: skip
def test_a_settings_file_that_is_not_a_regular_file_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str, command: str
) -> None:
    settings = tmp_path / "settings.toml"
    KINDS[kind](settings)
    argv = _commands(tmp_path, settings)[command]
    assert MAINS[command.split()[0]](argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "settings.toml" in err, err  # refused for the settings file, not for another input
