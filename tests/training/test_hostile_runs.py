"""A run folder left by a vt-train that did not finish: marked in run.json (``status``), and
replaced by the corrected command with another configuration (the old folder is moved aside,
nothing in it lost); a finished run, or one another vt-train is writing, still is not."""

from __future__ import annotations

import fcntl
import json
from pathlib import Path

import pytest

from tests.support.errors import assert_one_line_error
from tests.support.train_cli import fail_at_curves, train_argv
from training.cli import main as train_main
from training.run_folder import RUN_LOCK, run_status

pytestmark = pytest.mark.slow  # every test is a whole vt-train run or two


def _one_line(capsys: pytest.CaptureFixture[str], code: int, needle: str) -> None:
    err = capsys.readouterr().err
    assert_one_line_error(code, err, needle, keep=lambda line: line.startswith("vt-train:"))


def test_a_failed_run_is_marked_and_the_corrected_command_replaces_it(
    tiny_dataset: Path, tiny_preset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    assert fail_at_curves(tiny_dataset, run, tiny_preset).returncode == 2
    old = json.loads((run / "run.json").read_text())
    assert run_status(old) == "failed" and old["error"]
    old_ckpt = (run / "tactile-reg" / "model.ckpt").read_bytes()
    # the corrected command, with another configuration: the failed run is moved aside
    assert train_main(train_argv(tiny_dataset, run, tiny_preset, "--seed", "6")) == 0
    err = capsys.readouterr().err
    aside = tmp_path / "run.failed-1"
    assert f"moved it to {aside}" in err
    assert (aside / "tactile-reg" / "model.ckpt").read_bytes() == old_ckpt
    assert json.loads((aside / "run.json").read_text())["status"] == "failed"
    new = json.loads((run / "run.json").read_text())
    assert new["status"] == "finished" and new["config"]["seed"] == 6
    # a finished run is still not replaced by another configuration
    _one_line(
        capsys,
        train_main(train_argv(tiny_dataset, run, tiny_preset, "--seed", "7")),
        "finished run with another configuration",
    )
    assert json.loads((run / "run.json").read_text())["config"]["seed"] == 6


def _stopped_run(run: Path, dataset: Path, preset: Path, status: str) -> None:
    """A finished run rewritten to say it stopped with ``status`` (as a killed or interrupted
    vt-train leaves it)."""
    assert train_main(train_argv(dataset, run, preset)) == 0
    record = json.loads((run / "run.json").read_text())
    record["status"] = status
    record.pop("finished_at", None)
    (run / "run.json").write_text(json.dumps(record))


@pytest.mark.parametrize("status", ["interrupted", "running"])
def test_a_run_that_stopped_without_finishing_is_replaced(
    status: str,
    tiny_dataset: Path,
    tiny_preset: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    run = tmp_path / "run"
    _stopped_run(run, tiny_dataset, tiny_preset, status)
    capsys.readouterr()
    assert train_main(train_argv(tiny_dataset, run, tiny_preset, "--seed", "6")) == 0
    assert f"({status})" in capsys.readouterr().err
    assert (tmp_path / "run.failed-1" / "run.json").exists()


def test_a_run_another_vt_train_is_writing_is_not_replaced(
    tiny_dataset: Path, tiny_preset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    _stopped_run(run, tiny_dataset, tiny_preset, "running")
    capsys.readouterr()
    with open(run / RUN_LOCK, "a", encoding="utf-8") as held:
        fcntl.flock(held.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        code = train_main(train_argv(tiny_dataset, run, tiny_preset, "--seed", "6"))
    _one_line(capsys, code, "another vt-train is running in it")
    assert not (tmp_path / "run.failed-1").exists()


def test_a_run_record_from_before_status_keeps_its_meaning() -> None:
    assert run_status({"finished_at": "2026-01-01T00:00:00+0000"}) == "finished"
    assert run_status({}) == "unknown"
    assert run_status({"status": "failed"}) == "failed"
