"""vt-record --grip-force: every trial of the batch closes with the commanded force."""

from __future__ import annotations

from pathlib import Path

import pytest

from recorder.cli import record_main
from schemas import topics as T
from schemas.log import open_log


def _close_forces(log_path: Path) -> list[float]:
    log = open_log(log_path)
    cmds = [log.decode(r) for r in log.raw if r.topic == T.GRIPPER_COMMAND]
    return [c.force_n for c in cmds if c.plan != "open"]


def test_every_trial_closes_with_the_commanded_force(tmp_path: Path) -> None:
    out = tmp_path / "b"
    argv = ["--trials", "2", "--grip-force", "6.5", "--hold", "0.3", "--out", str(out), "-q"]
    assert record_main(argv) == 0
    for log in sorted(out.glob("*.mcap")):
        assert _close_forces(log) == [6.5]


def test_a_resume_with_another_grip_force_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "b"
    assert record_main(["--grip-force", "3", "--hold", "0.3", "--out", str(out), "-q"]) == 0
    argv = ["--trials", "2", "--grip-force", "5", "--hold", "0.3", "--out", str(out), "--resume"]
    assert record_main([*argv, "-q"]) == 2
    err = capsys.readouterr().err
    assert "--grip-force-n 5.0 contradicts the batch" in err and "Traceback" not in err


def test_an_impossible_grip_force_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert record_main(["--grip-force", "-1", "--out", str(tmp_path / "b"), "-q"]) == 2
    assert "--grip-force-n must lie in" in capsys.readouterr().err
