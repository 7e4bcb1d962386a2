"""The OpenCV camera with a video file standing in for a webcam, and the optional UR arm."""

from __future__ import annotations

import importlib.util
import sys
import time
import types
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from rigs.hardware.camera import OpenCVCamera
from rigs.hardware.config import ArmConfig, CameraConfig
from rigs.hardware.emulators import write_test_video
from rigs.hardware.ur import URArm
from schemas.errors import DeviceError


@pytest.fixture(scope="module")
def video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("camera") / "bench.avi"
    return write_test_video(path, frames=12, width=160, height=120, fps=30.0)


def _camera(video: Path, **kwargs: Any) -> OpenCVCamera:
    settings: dict[str, Any] = {"width": 160, "height": 120, "fps": 30.0, **kwargs}
    camera = OpenCVCamera(CameraConfig(source=str(video), **settings))
    camera.connect()
    return camera


def _frames(camera: OpenCVCamera, count: int) -> list[tuple[np.ndarray, int]]:
    out: list[tuple[np.ndarray, int]] = []
    deadline = time.monotonic() + 5.0
    while len(out) < count and time.monotonic() < deadline:
        got = camera.read()
        if got is not None:
            out.append(got)
    return out


def test_video_file_is_paced_to_the_configured_fps_and_loops(video: Path) -> None:
    camera = _camera(video, fps=50.0)
    try:
        assert camera.is_file and camera.info["source_kind"] == "file"
        camera.start()
        frames = _frames(camera, 25)  # past the 12-frame file: it loops
        assert len(frames) == 25
        stamps = np.array([t for _, t in frames], dtype=np.int64)
        period_s = np.median(np.diff(stamps)) / 1e9
        assert period_s == pytest.approx(1 / 50.0, rel=0.25)
        # the moving bar: frame i has it at column 8 i, so frame 12 is frame 0 again
        first, again = frames[0][0], frames[12][0]
        assert np.abs(first.astype(int) - again.astype(int)).mean() < 2.0
        assert np.abs(first.astype(int) - frames[6][0].astype(int)).mean() > 10.0
    finally:
        camera.close()


def test_frames_are_jpeg_at_the_configured_size_and_quality(video: Path) -> None:
    camera = _camera(video, width=80, height=60, jpeg_quality=95)
    low = _camera(video, width=80, height=60, jpeg_quality=20)
    try:
        camera.start()
        frame, _ = _frames(camera, 1)[0]
        assert frame.shape == (60, 80, 3)  # resized from the file's 160x120
        data = camera.encode(frame)
        assert data[:2] == b"\xff\xd8"
        decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert decoded is not None
        assert decoded.shape == (60, 80, 3)
        assert len(low.encode(frame)) < len(data)
    finally:
        camera.close()
        low.close()


def test_video_file_that_ends_without_loop_is_a_device_error(video: Path) -> None:
    camera = _camera(video, fps=200.0, loop=False)
    try:
        camera.start()
        with pytest.raises(DeviceError, match=r"end of the video file"):
            _frames(camera, 30)
    finally:
        camera.close()


def test_a_file_read_too_slowly_counts_missed_frames(video: Path) -> None:
    camera = _camera(video, fps=100.0)
    try:
        camera.start()
        assert len(_frames(camera, 3)) == 3 and camera.missed_frames == 0
        time.sleep(0.08)  # 8 frame periods without reading
        _frames(camera, 2)
        assert 5 <= camera.missed_frames <= 8
    finally:
        camera.close()


@pytest.mark.parametrize("source", ["/nonexistent/cam.avi", 57])
def test_missing_camera_is_a_device_error(source: str | int) -> None:
    camera = OpenCVCamera(CameraConfig(source=source))
    with pytest.raises(DeviceError, match=r"camera .*: cannot open"):
        camera.connect()


def test_file_that_is_not_a_video_is_a_device_error(tmp_path: Path) -> None:
    path = tmp_path / "notes.avi"
    path.write_text("not a video")
    with pytest.raises(DeviceError, match=r"camera .*notes.avi.*: (cannot open|opened but)"):
        OpenCVCamera(CameraConfig(source=str(path))).connect()


# -- the arm ---------------------------------------------------------------------------------------


@pytest.mark.skipif(
    importlib.util.find_spec("rtde_control") is not None, reason="ur_rtde is installed here"
)
def test_arm_without_ur_rtde_is_a_clear_device_error() -> None:
    arm = URArm(ArmConfig(host="192.0.2.1"))
    with pytest.raises(DeviceError, match=r"ur_rtde package is not installed; install it with"):
        arm.connect()


class _FakeRTDE:
    """Stands in for the arm controller's side of RTDE: a tool pose that moveL sets."""

    def __init__(self) -> None:
        self.pose = [0.4, -0.1, 0.2, 0.0, 3.14, 0.0]
        self.moves: list[list[float]] = []
        self.accept = True
        self.stopped = False

    def modules(self) -> dict[str, types.ModuleType]:
        fake = self
        control = types.ModuleType("rtde_control")
        receive = types.ModuleType("rtde_receive")

        class Control:
            def __init__(self, host: str) -> None:
                assert host == "192.0.2.1"

            def moveL(self, pose: list[float], speed: float, accel: float) -> bool:
                assert (speed, accel) == (0.05, 0.25)
                fake.moves.append(list(pose))
                if fake.accept:
                    fake.pose = list(pose)
                return fake.accept

            def stopScript(self) -> None:
                fake.stopped = True

            def disconnect(self) -> None:
                pass

        class Receive:
            def __init__(self, host: str, frequency: float) -> None:
                assert frequency == 125.0

            def getActualTCPPose(self) -> list[float]:
                return list(fake.pose)

            def disconnect(self) -> None:
                pass

        control.RTDEControlInterface = Control  # type: ignore[attr-defined]
        receive.RTDEReceiveInterface = Receive  # type: ignore[attr-defined]
        return {"rtde_control": control, "rtde_receive": receive}


def test_arm_moves_relative_to_the_grasp_pose_within_limits(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    fake = _FakeRTDE()
    for name, module in fake.modules().items():
        monkeypatch.setitem(sys.modules, name, module)
    arm = URArm(ArmConfig(host="192.0.2.1", max_lift_m=0.15))
    arm.connect()
    try:
        arm.mark_grasp_pose()
        arm.lift(0.10)
        assert fake.pose[:3] == pytest.approx([0.4, -0.1, 0.3])
        arm.move(dx_m=0.05)
        assert fake.pose[:3] == pytest.approx([0.45, -0.1, 0.3])
        with pytest.raises(DeviceError, match=r"beyond max_lift_m = 0.15"):
            arm.move(dz_m=0.10)
        with pytest.raises(DeviceError, match=r"lift of 0.2 m outside 0..0.15"):
            arm.lift(0.2)
        arm.lower()
        assert fake.pose == pytest.approx([0.4, -0.1, 0.2, 0.0, 3.14, 0.0])
        fake.accept = False
        with pytest.raises(DeviceError, match=r"moveL to .* failed \(protective stop"):
            arm.lift(0.05)
    finally:
        arm.close()
    assert fake.stopped
