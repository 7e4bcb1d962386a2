"""The Rerun view never takes its host down: a failure warns (strict mode raises)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from replay.views import ReplayView, ViewTarget, ViewWarning
from schemas.errors import OutputExistsError
from tests.support.replay import rrd_entities, run_cli


def test_an_unwritable_recording_warns_and_the_caller_goes_on(tmp_path: Path) -> None:
    with pytest.warns(ViewWarning, match="could not open the recording"):
        view = ReplayView(ViewTarget(rrd=tmp_path / "missing" / "x.rrd"), recording_name="t")
    assert not view.active
    view.tactile(0, np.zeros(27))
    view.scalar("/volume/estimate", 0, 1.0)
    view.event(0, "phase fill")
    view.flush_columns()
    assert view.close() is None


def test_bad_data_warns_once_and_stops_the_view(tmp_path: Path) -> None:
    view = ReplayView(ViewTarget(rrd=tmp_path / "x.rrd"), recording_name="t")
    view.scalar("/volume/estimate", 0, 1.0)
    view._buffer("/tactile/bx", 0, np.zeros(9))
    view._buffer("/tactile/bx", 1, np.zeros(4))  # a ragged trace cannot be sent as columns
    with pytest.warns(ViewWarning, match="could not send /tactile/bx"):
        view.flush_columns()
    assert not view.active
    view.scalar("/volume/estimate", 2, 2.0)  # ignored, no second warning
    view.flush_columns()
    view.close()


def test_strict_mode_raises(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="Failed to create file"):
        ReplayView(ViewTarget(rrd=tmp_path / "missing" / "x.rrd"), recording_name="t", strict=True)


def test_a_recording_is_published_whole_and_never_over_a_file(tmp_path: Path) -> None:
    path = tmp_path / "x.rrd"
    view = ReplayView(ViewTarget(rrd=path), recording_name="t", strict=True)
    times = range(0, 2_000_000_000, 100_000_000)
    for t in times:
        view.tactile(t, np.arange(27, dtype=float))
        view.scalar("/volume/estimate", t, t / 1e8)
    assert not path.exists()  # written under a temporary name until closed
    assert view.close() == path
    assert run_cli("rerun", "rrd", "verify", path).returncode == 0
    rows = rrd_entities(path)
    assert rows["/tactile/bz"]["Scalars:scalars"] == len(times)
    assert rows["/volume/estimate"]["Scalars:scalars"] == len(times)
    with pytest.raises(OutputExistsError):
        ReplayView(ViewTarget(rrd=path), recording_name="t")


def test_a_failed_replay_leaves_no_partial_recording(tmp_path: Path) -> None:
    path = tmp_path / "x.rrd"
    with pytest.raises(ZeroDivisionError), ReplayView(ViewTarget(rrd=path), recording_name="t"):
        _ = 1 / 0
    assert not path.exists()
    assert not list(tmp_path.iterdir())
