"""vt-check on logs of the camera-free simulated rig (the camera topic is optional there)."""

from __future__ import annotations

from pathlib import Path

from recorder.cli import record_main
from schemas.validate import check_log


def test_a_camera_free_log_passes_the_checker(tmp_path: Path) -> None:
    out = tmp_path / "batch"
    assert record_main(["--no-camera", "--fill-to", "30", "--out", str(out), "-q"]) == 0
    (log,) = sorted(out.glob("*.mcap"))
    report = check_log(log)
    assert report.ok, report.lines()
