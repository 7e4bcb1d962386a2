"""vt-label on damaged and unusable inputs: truncated, recovered, foreign, corrupt and duplicated
logs, bad options, a killed run, a trial that never reached hold."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from labeling.cli import main
from labeling.contract import ARROW_SCHEMA, read_manifest
from recorder.recover import recover_log
from recorder.writer import TrialWriter
from schemas import topics as T
from schemas.messages import TactileFrame, TrialEvent
from schemas.metadata import TrialMetadata
from tests.labeling.expect import expected_pairs, snapshot, write_dataset_logs
from tests.support.labels import write_trial, write_trials

BIN = Path(sys.executable).parent


# -- fixtures ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def raw(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The folder of :func:`write_dataset_logs`'s logs."""
    folder, _ = write_dataset_logs(tmp_path_factory.mktemp("raw"))
    return folder


# -- damaged and unusable inputs --------------------------------------------------------------------


def test_truncated_log_labeled_from_what_it_holds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    raw = tmp_path / "raw"
    raw.mkdir()
    whole = write_trial(raw / "whole.mcap", trial_id="whole", seed=3)
    cut = raw / "cut.mcap"
    write_trial(tmp_path / "cut_src.mcap", trial_id="cut", seed=3, close=False)
    data = (tmp_path / "cut_src.mcap").read_bytes()
    cut.write_bytes(data[: len(data) * 3 // 4])
    out = tmp_path / "ds"
    assert main([str(raw), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "cut.mcap: truncated" in err
    entries = {e.trial_id: e for e in read_manifest(out).trials}
    assert entries["cut"].status == "truncated" and "truncated after" in entries["cut"].note
    assert entries["whole"].status == "complete"
    assert 0 < entries["cut"].n_pairs < entries["whole"].n_pairs
    cut_times = pq.read_table(out / entries["cut"].file).column("log_time_ns").to_pylist()
    assert cut_times == [whole.tactile_ns[i] for i, _ in expected_pairs(whole)][: len(cut_times)]
    # The same log rebuilt by vt-recover replaces the truncated one and is marked recovered.
    recover_log(cut, raw / "cut.recovered.mcap", fsync=False)
    cut.unlink()
    assert main([str(raw), "--out", str(out), "-q"]) == 0
    entries = {e.trial_id: e for e in read_manifest(out).trials}
    assert entries["cut"].status == "recovered" and "vt-recover" in entries["cut"].note
    recovered = pq.read_table(out / entries["cut"].file).column("log_time_ns").to_pylist()
    assert recovered == cut_times


def test_foreign_and_corrupt_logs_skipped_rest_exported(
    raw: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "notes.mcap").write_text("not a log\n")
    (bad / "empty.mcap").write_bytes(b"")
    good = raw / "hw" / "hw_static.mcap"
    damaged = bytearray(good.read_bytes())
    damaged[len(damaged) // 2 : len(damaged) // 2 + 64] = b"\xff" * 64
    (bad / "damaged.mcap").write_bytes(bytes(damaged))
    out = tmp_path / "ds"
    assert main([str(bad), str(raw / "sim"), "--out", str(out), "-q"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3
    assert all(line.startswith("vt-label: skipped ") for line in err)
    assert any("notes.mcap: not an MCAP file" in line for line in err)
    assert any("empty.mcap: empty file" in line for line in err)
    assert any("damaged.mcap" in line for line in err)
    assert len(read_manifest(out).trials) == 3


def test_same_trial_twice_keeps_the_first(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    write_trial(tmp_path / "a" / "x.mcap", trial_id="same", seed=1)
    write_trial(tmp_path / "b" / "x.mcap", trial_id="same", seed=2)
    out = tmp_path / "ds"
    assert main([str(tmp_path / "b"), str(tmp_path / "a"), "--out", str(out), "-q"]) == 1
    assert "trial id 'same' is also the id of" in capsys.readouterr().err
    (entry,) = read_manifest(out).trials
    assert entry.source_log == "../a/x.mcap"


@pytest.mark.parametrize(
    ("setup", "args", "message"),
    [
        ("file", ["--out", "{out}"], "exists and is not a folder"),
        ("other", ["--out", "{out}"], "holds other files and no dataset"),
        ("none", ["--out", "{out}", "--tolerance-ms", "-1"], "--tolerance-ms"),
        ("none", ["--out", "{out}", "--jobs", "0"], "--jobs"),
    ],
)
def test_bad_out_or_options_one_line_exit_2(
    raw: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    setup: str,
    args: list[str],
    message: str,
) -> None:
    out = tmp_path / "out"
    if setup == "file":
        out.write_text("x")
    elif setup == "other":
        out.mkdir()
        (out / "thesis.pdf").write_text("x")
    assert main([str(raw / "hw"), *(a.format(out=out) for a in args)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
    assert setup != "none" or not out.exists()


def test_dataset_of_another_version_refused(
    raw: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ds"
    out.mkdir()
    (out / "manifest.json").write_text('{"dataset_version": "9.0"}')
    assert main([str(raw / "hw"), "--out", str(out)]) == 2
    assert "dataset version '9.0'" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json"]


def test_no_inputs_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "empty").mkdir()
    assert main([str(tmp_path / "empty"), "--out", str(tmp_path / "ds")]) == 2
    assert "no trial logs" in capsys.readouterr().err
    assert main([str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "ds")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()


# -- a crash mid-run -------------------------------------------------------------------------------


@pytest.mark.slow
def test_killed_run_then_rerun_equals_clean_run(tmp_path: Path) -> None:
    raw = tmp_path / "raw"
    write_trials(raw, 10, hold_s=4.0)
    clean, killed = tmp_path / "clean", tmp_path / "killed"
    cmd = [str(BIN / "vt-label"), str(raw), "-q", "--out"]
    proc = subprocess.Popen(
        [*cmd, str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    trials = killed / "trials"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not any(trials.glob("*.parquet")):
        time.sleep(0.001)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = sorted(trials.glob("*.parquet"))
    assert 0 < len(finished) < 10, "the run was not killed mid-way"
    assert not (killed / "manifest.json").exists()
    for path in finished:  # whatever is visible is whole
        assert pq.read_table(path).num_rows > 0
    rerun = subprocess.run([*cmd, str(killed)], capture_output=True, text=True, check=False)
    assert rerun.returncode == 0, rerun.stderr
    assert f"{10 - len(finished)} labeled, {len(finished)} unchanged" in rerun.stdout
    assert subprocess.run([*cmd, str(clean)], capture_output=True, check=False).returncode == 0
    assert snapshot(killed) == snapshot(clean)
    assert not [p for p in trials.iterdir() if ".tmp-" in p.name]
    # A run that changes the dataset withdraws the manifest until it has finished.
    proc = subprocess.Popen(
        [*cmd, str(killed), "--tolerance-ms", "20"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    while time.monotonic() < deadline and (killed / "manifest.json").exists():
        time.sleep(0.001)
    still_running = proc.poll() is None
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert still_running and not (killed / "manifest.json").exists()


def test_console_script_one_line_usage_error(tmp_path: Path) -> None:
    done = subprocess.run(
        [str(BIN / "vt-label"), str(tmp_path)], capture_output=True, text=True, check=False
    )
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "--out" in done.stderr
    assert shutil.which("vt-label", path=str(BIN))


def test_trial_without_hold_gives_an_empty_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "raw" / "early.mcap"
    path.parent.mkdir()
    meta = TrialMetadata(trial_id="early", rig="sim", premeasured_volume_ml=3.0)
    with TrialWriter(path, meta, fsync=False) as w:
        w.write(T.EVENTS, TrialEvent(kind=TrialEvent.PHASE, phase="approach"), log_time_ns=1)
        for k in range(5):
            w.write(T.TACTILE, TactileFrame(flux_ut=[1.0] * 27), log_time_ns=10 + k)
        w.write(T.EVENTS, TrialEvent(kind=TrialEvent.INTERRUPTED), log_time_ns=20)
    out = tmp_path / "ds"
    # A run whose trials give no row at all is exit 1, with one line saying where they went.
    assert main([str(path.parent), "--out", str(out), "-q"]) == 1
    err = capsys.readouterr().err.splitlines()
    assert err[-1] == (
        "vt-label: no rows: the dataset is empty; of the 5 tactile frames of 1 trial: 5 outside "
        "the stable windows (from --settle-s after hold or fill starts to the release)"
    )
    assert [line for line in err if "no rows" in line] == err[-1:]
    (entry,) = read_manifest(out).trials
    assert (entry.n_pairs, entry.n_filtered, entry.n_tactile) == (0, 5, 5)
    assert "no stable window" in entry.note
    table = pq.read_table(out / entry.file)
    assert table.num_rows == 0 and table.schema.equals(ARROW_SCHEMA)
    assert read_manifest(out).tactile_mean == []
