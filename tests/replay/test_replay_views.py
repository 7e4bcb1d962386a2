"""The Rerun view never takes its host down: a failure warns (strict mode raises)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from recorder.view import CLASS_PROBS, TAXEL_COLORS, TAXEL_NAMES, skin_rgb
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


def test_the_skin_picture_by_and_class_probabilities_are_logged(tmp_path: Path) -> None:
    path = tmp_path / "x.rrd"
    view = ReplayView(ViewTarget(rrd=path), recording_name="t", strict=True)
    for k in range(4):
        frame = np.zeros(27)
        frame[2] = 10.0 * k  # taxel 0's Bz rises: its pixel brightens
        view.tactile(k * 100_000_000, frame)
        view.class_probabilities(CLASS_PROBS, k * 100_000_000, [0.5, 0.5])
    view.class_probabilities(CLASS_PROBS, 5, [])  # no class head: nothing
    assert view.close() == path
    assert run_cli("rerun", "rrd", "verify", path).returncode == 0
    rows = rrd_entities(path)
    assert rows["/tactile/by"]["Scalars:scalars"] == 4
    assert rows["/tactile/skin"]["Image:buffer"] == 4
    assert rows[CLASS_PROBS]["BarChart:values"] == 4


def test_skin_colours_run_from_black_to_white() -> None:
    rgb = skin_rgb(np.linspace(0.0, 1.0, 9))
    assert rgb.shape == (3, 3, 3) and rgb.dtype == np.uint8
    assert rgb[0, 0].tolist() == [0, 0, 0] and rgb[2, 2].tolist() == [255, 255, 255]
    assert len({tuple(c) for c in TAXEL_COLORS}) == len(TAXEL_NAMES) == 9
