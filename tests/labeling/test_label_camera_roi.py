"""vt-label: frames cut to the log's camera region before fitting, and the paper's whole frame."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from labeling.cli import main
from labeling.contract import IMAGE_SIZE, JPEG_QUALITY, fit_image, read_manifest
from labeling.images import reencode_jpeg
from tests.support.labels import Synth, write_trial

ROI = [56, 30, 48, 72]  # [x, y, width, height] of a 160 x 120 frame: the cup in the middle
_COMMON: dict[str, Any] = {"hold_s": 1.0, "keep_frames": True}


@pytest.fixture(scope="module")
def raw(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Synth]:
    root = tmp_path_factory.mktemp("raw")
    return {
        "a": write_trial(root / "a" / "a.mcap", trial_id="a", camera_roi_px=ROI, **_COMMON),
        "b": write_trial(root / "a" / "b.mcap", trial_id="b", camera_roi_px=ROI, seed=3, **_COMMON),
        "whole": write_trial(root / "w" / "whole.mcap", trial_id="whole", seed=4, **_COMMON),
    }


def _stored(dataset: Path, trial_id: str) -> tuple[list[bytes], list[int]]:
    entry = next(e for e in read_manifest(dataset).trials if e.trial_id == trial_id)
    table = pq.read_table(dataset / entry.file, columns=["image_jpeg", "image_time_ns"])
    return table.column("image_jpeg").to_pylist(), table.column("image_time_ns").to_pylist()


def test_frames_are_cut_to_the_logs_camera_region_then_fitted(
    raw: dict[str, Synth], tmp_path: Path
) -> None:
    out = tmp_path / "ds"
    assert main([str(raw["a"].path.parent), "--out", str(out), "-q"]) == 0
    manifest = read_manifest(out)
    assert manifest.image_roi == "log" and manifest.image_roi_px == ROI
    assert [e.image_roi_px for e in manifest.trials] == [ROI, ROI]
    synth = raw["a"]
    images, times = _stored(out, "a")
    for jpeg, t in zip(images[:5], times[:5], strict=True):
        frame = synth.frames[synth.camera_ns.index(t)]
        # exactly the labeler's function with the region: the same bytes
        want = reencode_jpeg(frame, size=IMAGE_SIZE, fit="squash", quality=JPEG_QUALITY, roi_px=ROI)
        assert jpeg == want
        decoded = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        bgr = cv2.imdecode(np.frombuffer(frame, np.uint8), cv2.IMREAD_COLOR)
        cut = fit_image(bgr[30:102, 56:104], size=IMAGE_SIZE)
        assert np.abs(decoded.astype(int) - cut.astype(int)).mean() < 2.0
        # not the whole frame fitted
        whole = fit_image(bgr, size=IMAGE_SIZE)
        assert np.abs(decoded.astype(int) - whole.astype(int)).mean() > 10


def test_image_roi_none_keeps_the_whole_frame(raw: dict[str, Synth], tmp_path: Path) -> None:
    out = tmp_path / "ds"
    assert main([str(raw["a"].path), "--out", str(out), "-q", "--image-roi", "none"]) == 0
    manifest = read_manifest(out)
    assert manifest.image_roi == "none" and manifest.image_roi_px is None
    assert manifest.trials[0].image_roi_px is None
    synth = raw["a"]
    images, times = _stored(out, "a")
    frame = synth.frames[synth.camera_ns.index(times[0])]
    assert images[0] == reencode_jpeg(frame, size=IMAGE_SIZE, fit="squash", quality=JPEG_QUALITY)
    # switching the option relabels (the settings digest covers it)
    assert main([str(raw["a"].path), "--out", str(out), "-q"]) == 0
    assert read_manifest(out).image_roi_px == ROI


def test_trials_cut_to_different_regions_are_reported(
    raw: dict[str, Synth], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ds"
    assert main([str(raw["a"].path), str(raw["whole"].path), "--out", str(out), "-q"]) == 1
    err = capsys.readouterr().err
    line = next(ln for ln in err.splitlines() if "camera regions" in ln)
    assert "whole frame" in line and "[56, 30, 48, 72]" in line and "--image-roi none" in line
    manifest = read_manifest(out)  # written all the same
    assert manifest.image_roi_px is None
    assert {e.trial_id: e.image_roi_px for e in manifest.trials} == {"a": ROI, "whole": None}


@pytest.mark.parametrize(
    ("roi", "message"),
    [
        ([500, 400, 50, 50], "less than 8 x 8 px"),
        ([10, 10, 50], "is not [x, y, width, height]"),
        ([10, 10, 0, 20], "is not [x, y, width, height]"),
    ],
)
def test_a_region_that_misses_the_frame_skips_the_log_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], roi: list[int], message: str
) -> None:
    bad = write_trial(tmp_path / "raw" / "bad.mcap", trial_id="bad", hold_s=1.0, camera_roi_px=roi)
    good = write_trial(tmp_path / "raw" / "good.mcap", trial_id="good", hold_s=1.0)
    out = tmp_path / "ds"
    assert main([str(bad.path), str(good.path), "--out", str(out), "-q"]) == 1
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if "bad.mcap" in ln]
    assert len(lines) == 1 and message in lines[0] and "--image-roi none" in lines[0], err
    assert [e.trial_id for e in read_manifest(out).trials] == ["good"]
    # the whole frame labels it
    assert (
        main([str(bad.path), str(good.path), "--out", str(out), "-q", "--image-roi", "none"]) == 0
    )


def test_bad_image_roi_option_is_one_line_exit_2(
    raw: dict[str, Synth], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as stop:  # argparse's usage error
        main([str(raw["a"].path), "--out", str(tmp_path / "ds"), "--image-roi", "cup"])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--image-roi" in err
    assert not (tmp_path / "ds").exists()
