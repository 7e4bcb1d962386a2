"""vt-label into an existing dataset: it adds and updates trials, keeps the trials whose logs
are not among the inputs (``--prune`` removes them), and relabels a trial whose log changed."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from labeling.cli import main
from labeling.contract import read_manifest
from labeling.store import read_footer
from tests.labeling.expect import sha, snapshot
from tests.support.labels import write_trial, write_trials


def _trial_names(out: Path) -> list[str]:
    return sorted(p.name for p in (out / "trials").iterdir() if not p.name.startswith("."))


@pytest.fixture()
def raw(tmp_path: Path) -> Path:
    """Two static trials under ``raw/a`` and one fill under ``raw/b``."""
    write_trials(tmp_path / "raw" / "a", 2)
    write_trial(
        tmp_path / "raw" / "b" / "fill_0000.mcap", trial_id="fill_0000", scenario="fill", seed=7
    )
    return tmp_path / "raw"


def test_fewer_inputs_keep_the_other_trials(
    raw: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ds"
    assert main([str(raw / "a"), str(raw / "b"), "--out", str(out), "-q"]) == 0
    before = snapshot(out)
    capsys.readouterr()
    assert main([str(raw / "a"), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "0 labeled, 2 unchanged, 1 kept whose logs are not among the inputs)" in captured.out
    assert "removed" not in captured.out + captured.err
    # Nothing changed: the kept trial keeps its file and its manifest entry (source included).
    assert snapshot(out) == before
    entries = {e.trial_id: e for e in read_manifest(out).trials}
    assert sorted(entries) == ["fill_0000", "trial_0000", "trial_0001"]
    assert entries["fill_0000"].source_log == "../raw/b/fill_0000.mcap"


def test_prune_removes_them_and_says_so(
    raw: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ds"
    assert main([str(raw), "--out", str(out), "-q"]) == 0
    capsys.readouterr()
    assert main([str(raw / "b"), "--out", str(out), "--prune"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "removed trials/trial_0000.parquet: its log is not among the inputs (--prune)" in lines
    assert "removed trials/trial_0001.parquet: its log is not among the inputs (--prune)" in lines
    assert lines[-1].endswith("(0 labeled, 1 unchanged, 2 removed by --prune)")
    assert _trial_names(out) == ["fill_0000.parquet"]
    assert [e.trial_id for e in read_manifest(out).trials] == ["fill_0000"]


def test_a_trial_whose_log_changed_is_relabeled(
    raw: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ds"
    assert main([str(raw), "--out", str(out), "-q"]) == 0
    unchanged = (out / "trials" / "trial_0000.parquet").read_bytes()
    log = raw / "a" / "trial_0001.mcap"
    write_trial(log.with_name("new.mcap"), trial_id="trial_0001", volume_ml=99.0, seed=21)
    log.with_name("new.mcap").replace(log)  # the same trial, recorded again
    capsys.readouterr()
    assert main([str(raw / "a"), "--out", str(out)]) == 0
    assert "1 labeled, 1 unchanged, 1 kept whose logs" in capsys.readouterr().out
    footer = read_footer(out / "trials" / "trial_0001.parquet")
    assert footer is not None and footer.entry.sha256 == sha(log)
    assert (out / "trials" / "trial_0000.parquet").read_bytes() == unchanged
    entries = {e.trial_id: e for e in read_manifest(out).trials}
    assert entries["trial_0001"].sha256 == sha(log)
    assert sorted(entries) == ["fill_0000", "trial_0000", "trial_0001"]


def test_a_trial_of_the_same_id_from_another_log_is_noted(
    raw: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ds"
    assert main([str(raw / "a"), "--out", str(out), "-q"]) == 0
    other = tmp_path / "again" / "trial_0000.mcap"
    write_trial(other, trial_id="trial_0000", volume_ml=77.0, seed=33)
    capsys.readouterr()
    assert main([str(other), "--out", str(out), "-q"]) == 0
    err = capsys.readouterr().err
    assert (
        "note: trials/trial_0000.parquet: labeled from ../again/trial_0000.mcap, which replaces "
        "the trial of the same id labeled from ../raw/a/trial_0000.mcap"
    ) in err


def test_trials_of_other_settings_outside_the_inputs_stay_out_of_the_manifest(
    raw: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ds"
    assert main([str(raw), "--out", str(out), "-q"]) == 0
    fill = (out / "trials" / "fill_0000.parquet").read_bytes()
    capsys.readouterr()
    # New settings for raw/a only: the fill's file cannot be described with them.
    assert main([str(raw / "a"), "--out", str(out), "-q", "--tolerance-ms", "20"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "vt-label: left out of the manifest: trials/fill_0000.parquet: labeled with other "
        "settings (or by another version), and their logs are not among the inputs; label "
        "them again with their logs, or pass --prune to remove them"
    ]
    assert (out / "trials" / "fill_0000.parquet").read_bytes() == fill
    assert [e.trial_id for e in read_manifest(out).trials] == ["trial_0000", "trial_0001"]
    # Given their logs again, they come back, relabeled with the new settings.
    assert main([str(raw), "--out", str(out), "-q", "--tolerance-ms", "20"]) == 0
    assert len(read_manifest(out).trials) == 3
    assert main([str(raw / "a"), "--out", str(out), "-q", "--tolerance-ms", "30"]) == 1
    assert main([str(raw / "a"), "--out", str(out), "-q", "--tolerance-ms", "30", "--prune"]) == 0
    assert _trial_names(out) == ["trial_0000.parquet", "trial_0001.parquet"]


def test_kept_trials_survive_a_stopped_run(raw: Path, tmp_path: Path) -> None:
    """No manifest (a run was stopped): the trials outside the inputs still stay, without a
    source."""
    out = tmp_path / "ds"
    assert main([str(raw), "--out", str(out), "-q"]) == 0
    (out / "manifest.json").unlink()
    shutil.rmtree(raw / "b")
    assert main([str(raw), "--out", str(out), "-q"]) == 0
    entries = {e.trial_id: e for e in read_manifest(out).trials}
    assert sorted(entries) == ["fill_0000", "trial_0000", "trial_0001"]
    assert entries["fill_0000"].source_log == ""
