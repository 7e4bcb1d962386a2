"""Progress lines of vt-train: the rate's unit, the job's ETA, and curves of a one-epoch run."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from training.curves import plot_curves
from training.progress import EpochProgress, JobProgress, format_duration, model_kind


def test_durations_are_short() -> None:
    assert format_duration(42.4) == "42s"
    assert format_duration(185) == "3m05s"
    assert format_duration(2 * 3600 + 7 * 60 + 30) == "2h07m"
    assert format_duration(-3) == "0s"


def test_model_kinds() -> None:
    assert model_kind("vision") == model_kind("fused") == "image"
    assert model_kind("tactile") == "tactile"


def test_eta_is_unknown_before_any_epoch_then_per_kind() -> None:
    job = JobProgress([("tactile", 2), ("tactile", 2), ("image", 2)])
    assert job.total == 6
    assert job.eta_s() == (None, True)
    assert job.summary().endswith("ETA ?")
    job.epoch_done("tactile", 1.0)
    # the image epochs are estimated with the tactile mean: rough
    assert job.eta_s() == (pytest.approx(5.0), True)
    assert "ETA ~5s" in job.summary()
    job.epoch_done("tactile", 3.0)
    job.epoch_done("tactile", 2.0)
    job.epoch_done("tactile", 2.0)
    job.epoch_done("image", 100.0)
    # one image epoch left, at the image mean, not the overall one
    assert job.eta_s() == (pytest.approx(100.0), False)
    assert job.summary() == "job 5/6 epochs ETA 1m40s"


def test_eta_extrapolates_the_epoch_under_way_and_counts_skipped_epochs() -> None:
    job = JobProgress([("image", 4), ("image", 4)])
    job.skip("image", 4)  # a fold finished by an earlier invocation
    assert job.done == 4
    assert job.eta_s() == (None, True)
    # a quarter of the first timed epoch took 10 s: 30 s left of it, 3 more epochs of 40 s
    eta, rough = job.eta_s(current="image", fraction=0.25, elapsed=10.0)
    assert eta == pytest.approx(30.0 + 3 * 40.0) and not rough
    job.epoch_done("image", 40.0)
    assert job.eta_s() == (pytest.approx(120.0), False)
    job.skip("image", 99)  # never more than the plan holds
    assert job.done == job.total and job.eta_s() == (0.0, False)


def test_job_line_counts_models() -> None:
    job = JobProgress([("tactile", 1), ("tactile", 1)])
    job.epoch_done("tactile", 2.0)
    assert job.model_done()
    line = job.line()
    assert line.startswith("models 1/2, job 1/2 epochs ETA 2s, ")
    assert line.endswith("s spent")
    job.skip("tactile", 1)  # the second model was read back: trained nothing here
    assert not job.model_done() and job.models_done == 2


@pytest.mark.parametrize("unit", ["img", "pairs"])
def test_epoch_line_names_the_unit_and_the_job(unit: str) -> None:
    stream = io.StringIO()
    job = JobProgress([("tactile", 3)])
    bar = EpochProgress(
        "t fold 1/2 epoch 1/3", 4, unit=unit, job=job, kind="tactile", stream=stream
    )
    for step in range(1, 5):
        bar.update(step, loss=0.5, mae_ml=3.0, samples=32 * step)
    assert stream.getvalue() == ""  # not a terminal: only the finished line
    job.epoch_done("tactile", 2.0)
    bar.close(loss=0.5, mae_ml=3.0, samples=128, extra="held-out mae 4.00 ml")
    line = stream.getvalue()
    assert line.count("\n") == 1 and line.startswith("t fold 1/2 epoch 1/3 [####")
    assert f" {unit}/s " in line
    assert line.rstrip().endswith("held-out mae 4.00 ml | job 1/3 epochs ETA 4s")


def test_a_disabled_bar_prints_nothing() -> None:
    stream = io.StringIO()
    bar = EpochProgress("x", 1, stream=stream, enabled=False)
    bar.update(1, loss=1.0, mae_ml=1.0, samples=1)
    bar.close(loss=1.0, mae_ml=1.0, samples=1)
    assert stream.getvalue() == ""


def _coloured_pixels(path: Path) -> int:
    rgb = mpimg.imread(path)[..., :3]
    return int((rgb.max(axis=-1) - rgb.min(axis=-1) > 0.3).sum())  # not white, grey or black


def test_curves_of_a_single_epoch_are_not_empty(tmp_path: Path) -> None:
    one = {"epoch": 0, "train_loss": 0.7, "train_mae_ml": 5.0, "val_mae_ml": 6.0}
    plot_curves(tmp_path / "one.png", "fused-multi", {"fold 0": [one], "final": [dict(one)]})
    plot_curves(tmp_path / "none.png", "fused-multi", {"fold 0": []})
    assert _coloured_pixels(tmp_path / "one.png") > 20
    assert _coloured_pixels(tmp_path / "none.png") == 0
    assert not list(tmp_path.glob(".*tmp*"))


def test_curves_of_several_epochs(tmp_path: Path) -> None:
    hist = [
        {"epoch": e, "train_loss": 1.0 / (e + 1), "train_mae_ml": 9.0 - e, "val_mae_ml": None}
        for e in range(5)
    ]
    plot_curves(tmp_path / "c.png", "tactile-reg", {"fold 0": hist})
    assert _coloured_pixels(tmp_path / "c.png") > 100
    assert np.isfinite(mpimg.imread(tmp_path / "c.png")).all()


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_on_a_terminal_the_line_redraws_with_the_jobs_eta() -> None:
    stream = _Terminal()
    job = JobProgress([("image", 2)])
    job.epoch_done("image", 10.0)
    bar = EpochProgress("v epoch 2/2", 4, job=job, kind="image", stream=stream)
    bar.update(4, loss=1.0, mae_ml=2.0, samples=64)
    drawn = stream.getvalue()
    assert drawn.startswith("\r") and drawn.endswith("\x1b[K") and " img/s " in drawn
    assert "job 1/2 epochs ETA 10s" in drawn
    job.epoch_done("image", 10.0)
    bar.close(loss=1.0, mae_ml=2.0, samples=64)
    assert stream.getvalue().endswith("job 2/2 epochs ETA 0s\x1b[K\n")
