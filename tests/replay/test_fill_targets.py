"""One rule for a fill's target (recorder.pour.check_fill_target) in vt-record, vt-fill and
vt-replay: above the start volume, at most the labelled range; the same line from each."""

from __future__ import annotations

from pathlib import Path

import pytest

from recorder.cli import record_main
from recorder.pour import check_fill_target
from replay.cli import replay_main
from replay.fill_cli import fill_main
from schemas.errors import ConfigError
from schemas.log import open_log
from tests.support.labels import write_trial

TOO_MUCH = "must lie above the start volume (0 ml) and at most 150 ml, the labelled range"


@pytest.mark.parametrize("target", [0.5, 80.0, 150.0])
def test_targets_inside_the_range_pass(target: float) -> None:
    check_fill_target(target)


@pytest.mark.parametrize(
    ("target", "start"),
    [(0.0, 0.0), (-5.0, 0.0), (150.5, 0.0), (900.0, 0.0), (30.0, 30.0), (float("nan"), 0.0)],
)
def test_targets_outside_it_are_refused(target: float, start: float) -> None:
    with pytest.raises(ConfigError, match=r"^--target-ml .* must lie above the start volume"):
        check_fill_target(target, start_ml=start)


def test_vt_fill_vt_replay_and_vt_record_refuse_the_same_target(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "fill.mcap"
    write_trial(log, trial_id="fill", scenario="fill", volume_ml=0.0)
    no_model = str(tmp_path / "none.ckpt")
    assert replay_main([str(log), "--model", no_model, "--target-ml", "900"]) == 2
    replay_err = capsys.readouterr().err
    argv = ["--model", no_model, "--target-ml", "900", "--out", str(tmp_path / "f")]
    assert fill_main(argv) == 2
    fill_err = capsys.readouterr().err
    assert replay_err == f"vt-replay: error: --target-ml 900 {TOO_MUCH}\n"
    assert fill_err == f"vt-fill: error: --target-ml 900 {TOO_MUCH}\n"
    assert record_main(["--fill-to-ml", "900", "--out", str(tmp_path / "r"), "-q"]) == 2
    assert capsys.readouterr().err == f"vt-record: error: --fill-to-ml 900 {TOO_MUCH}\n"
    assert not (tmp_path / "f").exists() and not (tmp_path / "r").exists()


def test_vt_replay_measures_from_the_logs_start_volume(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "fill.mcap"
    write_trial(log, trial_id="fill", scenario="fill", volume_ml=30.0)
    start = open_log(log).metadata.premeasured_volume_ml
    assert start is not None and start > 0
    argv = [str(log), "--model", str(tmp_path / "none.ckpt"), "--target-ml", f"{start:g}"]
    assert replay_main(argv) == 2
    err = capsys.readouterr().err
    assert f"must lie above the start volume ({start:g} ml)" in err and err.count("\n") == 1
