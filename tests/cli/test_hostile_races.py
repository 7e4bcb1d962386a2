"""Two writers of one folder: a vt-record batch folder (and a vt-train run folder) has one
writer at a time, held by an fcntl lock; the loser exits 2 at once with one line and changes
nothing."""

from __future__ import annotations

import fcntl
import subprocess
import sys
import time
from pathlib import Path
from typing import IO

import pytest

from recorder.batch import BATCH_FILE, LOCK_NAME
from recorder.cli import check_main, record_main
from tests.support.errors import assert_one_line_error

BIN = Path(sys.executable).parent


def _held(path: Path) -> IO[str]:
    handle = open(path, "a", encoding="utf-8")  # noqa: SIM115
    fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    return handle


def test_two_batches_race_the_loser_of_an_existing_folder_exits_2_at_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "raw"
    out.mkdir()
    with _held(out / LOCK_NAME):  # another vt-record is writing the batch
        t0 = time.monotonic()
        code = record_main(["--out", str(out), "-q", "--hold", "0"])
        assert time.monotonic() - t0 < 5.0, "the loser waited"
    assert_one_line_error(code, capsys.readouterr().err, "another vt-record is writing this batch")
    assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]


def test_two_batches_race_the_loser_of_a_resume_exits_2_and_keeps_the_partial(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A batch being written has a ``.partial`` trial: the loser says the batch is busy (not
    that the trial was cut short) and touches nothing."""
    out = tmp_path / "raw"
    assert record_main(["--out", str(out), "-q", "--hold", "0"]) == 0
    live = out / ".trial_0001.mcap.partial"
    live.write_bytes(b"\x89MCAP0\r\n")
    with _held(out / LOCK_NAME):
        code = record_main(["--out", str(out), "-q", "--resume", "--trials", "2"])
    assert_one_line_error(code, capsys.readouterr().err, "another vt-record is writing this batch")
    assert live.read_bytes() == b"\x89MCAP0\r\n"


@pytest.mark.slow
def test_two_batches_race_into_one_new_folder_one_records_the_other_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "raw"
    argv = [str(BIN / "vt-record"), "--out", str(out), "-q", "--trials", "2", "--hold", "1"]
    procs = [subprocess.Popen(argv, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = []
    for p in procs:
        with p:
            _, err = p.communicate(timeout=170)
            results.append((p.returncode, err))
    codes = sorted(code for code, _ in results)
    assert codes == [0, 2], results
    loser = next(err for code, err in results if code == 2)
    assert "Traceback" not in loser and len(loser.strip().splitlines()) == 1, loser
    # the loser saw the batch being written, or (when it started late) the finished batch
    assert "another vt-record is writing" in loser or "refusing to overwrite" in loser, loser
    logs = sorted(p.name for p in out.glob("*.mcap"))
    assert logs == ["trial_0000.mcap", "trial_0001.mcap"] and (out / BATCH_FILE).exists()
    assert check_main([str(out / name) for name in logs]) == 0
    capsys.readouterr()
