"""vt-check passes what our own commands write: a recorded trial, vt-replay's estimate log
(``--out``) and a vt-fill batch, named as files or as folders; a bad estimate log is reported."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from recorder.cli import check_main
from replay.cli import fill_main, replay_main
from schemas.log import open_log
from schemas.validate import check_log, find_logs
from tests.support.replay import FILLED, record_sim_fill, tiny_checkpoint


@pytest.fixture(scope="module")
def fill_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_sim_fill(tmp_path_factory.mktemp("fill") / "raw")


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt"))


def test_the_raw_log_and_its_estimate_log_pass(
    fill_log: Path, ckpt: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    est = tmp_path / "est" / "estimates.mcap"
    est.parent.mkdir()
    assert replay_main([str(fill_log), "--model", str(ckpt), "--out", str(est), "-q"]) == 0
    capsys.readouterr()
    assert check_main([str(fill_log), str(est)]) == 0, capsys.readouterr().out
    out = capsys.readouterr().out
    assert "PROBLEMS" not in out and "estimates of trial" in out and " s of log time, " in out
    totals = out.splitlines()[-1]
    assert totals.startswith("vt-check: 2 logs checked: 2 ok, 0 with problems, 0 unreadable; ")
    assert totals.endswith(" s of log time")
    # a folder: every log under it; -v adds the messages per topic
    assert check_main([str(fill_log.parent), str(est.parent), "-v"]) == 0
    assert "/estimate/volume:" in capsys.readouterr().out


def test_a_fill_batch_folder_passes(
    ckpt: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "fills"
    argv = ["--model", str(ckpt), "--target-ml", "20", "--flow-ml-s", "15", "--hold-s", "0"]
    assert fill_main([*argv, "--out", str(out), "-q"]) in FILLED
    last = capsys.readouterr().out.splitlines()[-1]
    assert last.startswith(f"vt-fill: wrote 1 fill log in {out} (stopped: ")
    assert check_main([str(out), "-q"]) == 0  # -q: only the totals
    assert capsys.readouterr().out.startswith("vt-check: 1 log checked: 1 ok, 0 with problems")


def test_an_estimate_log_with_a_bad_estimate_is_reported(fill_log: Path, tmp_path: Path) -> None:
    from recorder.writer import TrialWriter
    from schemas import topics as T
    from schemas.messages import VolumeEstimate
    from schemas.metadata import TrialOutcome

    meta = open_log(fill_log).metadata
    path = tmp_path / "bad.mcap"
    writer = TrialWriter(path, dataclasses.replace(meta, notes="estimates"), topics=(T.ESTIMATE,))
    for i, volume in enumerate((1.0, math.nan)):
        t = meta.start_time_ns + i * 100_000_000
        msg = VolumeEstimate(input_time_ns=t, volume_ml=volume, model_id="m", latency_ns=1)
        writer.write(T.ESTIMATE, msg, log_time_ns=t)
    writer.close(TrialOutcome(status="complete", reason="replay"))
    report = check_log(path)
    assert report.kind == "estimates"
    assert report.problems == [f"{T.ESTIMATE}: 1 estimates with a non-finite volume"]


def test_folders_give_their_logs_and_a_missing_path_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "a" / "b").mkdir(parents=True)
    for name in ("a/x.mcap", "a/b/y.mcap", "a/.z.mcap.partial", "a/.hidden.mcap", "a/n.txt"):
        (tmp_path / name).write_bytes(b"")
    assert find_logs([tmp_path / "a"]) == [tmp_path / "a/b/y.mcap", tmp_path / "a/x.mcap"]
    assert check_main([str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such file or folder" in err
    assert check_main([str(tmp_path / "a" / "b" / "..")]) == 2  # empty files are unreadable
