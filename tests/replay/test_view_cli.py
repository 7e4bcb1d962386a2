"""vt-view: any trial log in Rerun with the default blueprint, no model; bad input is one line
and exit code 2; an existing output is never overwritten."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from recorder.view import APPLICATION_ID, TIMELINE
from recorder.writer import TrialWriter
from replay.view_cli import main
from schemas import topics as T
from schemas.log import open_log
from schemas.messages import VolumeEstimate
from schemas.metadata import TrialOutcome
from tests.support.replay import rrd_entities, run_cli

RAW_ENTITIES = (
    "/camera/image",
    "/tactile/bx",
    "/tactile/by",
    "/tactile/bz",
    "/tactile/skin",
    "/volume/ground_truth",
    "/commands/pump_logged",
    "/gripper/force_n",
    "/gripper/opening_mm",
    "/events",
)


def _verified(rrd: Path) -> str:
    """``rerun rrd print -vvv`` (chunk headers and cells) of an .rrd that ``rerun rrd verify``
    accepts."""
    verify = run_cli("rerun", "rrd", "verify", rrd)
    assert verify.returncode == 0, verify.stderr
    printed = run_cli("rerun", "rrd", "print", "-vvv", rrd)
    assert printed.returncode == 0, printed.stderr
    return printed.stdout


def _recordings(printed: str) -> set[str]:
    return set(re.findall(r"StoreId\(\s*Recording,\s*\"[^\"]+\",\s*\"([^\"]+)\"", printed))


def test_a_raw_log_is_shown_without_a_model(
    fill_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rrd = tmp_path / "view.rrd"
    assert main([str(fill_log), "--rerun", str(rrd), "--strict-view"]) == 0
    trial_id = open_log(fill_log).metadata.trial_id
    assert capsys.readouterr().out.startswith(f"{trial_id}: ")
    printed = _verified(rrd)
    rows = rrd_entities(rrd)
    for entity in RAW_ENTITIES:
        assert entity in rows, entity
    assert rows["/tactile/skin"]["Image:buffer"] == rows["/tactile/bx"]["Scalars:scalars"]
    assert "ViewportBlueprint" in printed and APPLICATION_ID in printed
    assert f"index_name: {TIMELINE}" in printed
    assert f"[{trial_id}]" in printed  # the recording's name (RecordingInfo:name)
    assert "SeriesLines:interpolation_mode" in printed  # pump and grip drawn as steps
    assert len(_recordings(printed)) == 1


def test_several_logs_are_one_recording_each_in_one_rrd(fill_log: Path, tmp_path: Path) -> None:
    rrd = tmp_path / "both.rrd"
    assert main([str(fill_log), str(fill_log), "--rerun", str(rrd), "-q"]) == 0
    assert len(_recordings(_verified(rrd))) == 2
    assert [p.name for p in tmp_path.iterdir()] == ["both.rrd"]  # no temporary files left


def test_logged_estimates_and_class_probabilities_are_shown(fill_log: Path, tmp_path: Path) -> None:
    log = open_log(fill_log)
    est = tmp_path / "est.mcap"
    writer = TrialWriter(est, dataclasses.replace(log.metadata), topics=(T.ESTIMATE,))
    for k in range(5):
        t = log.start_time_ns + k * 100_000_000
        msg = VolumeEstimate(
            input_time_ns=t,
            volume_ml=10.0 * k,
            filtered_volume_ml=9.0 * k,
            class_probabilities=[0.1] * 10,
            model_id="m",
        )
        writer.write(T.ESTIMATE, msg, log_time_ns=t)
    writer.close(TrialOutcome(status="complete", reason="replay"))
    rrd = tmp_path / "est.rrd"
    assert main([str(est), "--rerun", str(rrd), "--strict-view", "-q"]) == 0
    _verified(rrd)
    rows = rrd_entities(rrd)
    assert rows["/volume/estimate_logged"]["Scalars:scalars"] == 5
    assert rows["/volume/filtered_logged"]["Scalars:scalars"] == 5
    assert rows["/estimator/class_probs_logged"]["BarChart:values"] == 5


def test_an_existing_output_is_refused_and_kept(
    fill_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rrd = tmp_path / "view.rrd"
    rrd.write_bytes(b"keep")
    assert main([str(fill_log), "--rerun", str(rrd)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "refusing to overwrite" in err
    assert rrd.read_bytes() == b"keep"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["{tmp}/missing.mcap", "--rerun", "{tmp}/x.rrd"], "no such log file"),
        (["{tmp}/not_a_log.mcap", "--rerun", "{tmp}/x.rrd"], "not an MCAP file"),
        (["{log}"], "give one of --rerun [DEST], --spawn, --serve"),
        (["{log}", "--rerun", "{tmp}/x.txt"], "must end in .rrd"),
        (["{log}", "{log}", "--serve"], "--serve shows one log"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(
    fill_log: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    args: list[str],
    message: str,
) -> None:
    (tmp_path / "not_a_log.mcap").write_text("hello")
    argv = [a.format(tmp=tmp_path, log=fill_log) for a in args]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("vt-view: error: ") and message in err, err
    assert not (tmp_path / "x.rrd").exists()


def test_runs_as_a_module(fill_log: Path, tmp_path: Path) -> None:
    rrd = tmp_path / "m.rrd"
    res = run_cli("python", "-m", "replay.view_cli", fill_log, "--rerun", rrd)
    assert res.returncode == 0, res.stderr
    assert rrd.exists()
