"""The camera through OpenCV's ``VideoCapture``: a device index, a device path, a URL, or a
video file standing in for a camera in dry runs (paced to ``fps``, looped).

Settings are applied, then read back: a live camera that does not deliver the configured
width and height is refused (a dataset must not change resolution silently); the frame rate
and exposure it reports are recorded as they are (UVC drivers often report them loosely).
Frames from a video file of another size are resized to the configured one.

Capture times: for a live V4L2 camera, OpenCV's ``CAP_PROP_POS_MSEC`` is the driver's buffer
timestamp in ``CLOCK_MONOTONIC``, which maps exactly to log time; where it does not look like
one (other backends, streams), the host's time at ``grab()`` is used.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Final

import cv2
import numpy as np

from rigs.hardware.config import CameraConfig
from schemas.errors import DeviceError

_BACKENDS: Final = {
    "any": cv2.CAP_ANY,
    "v4l2": cv2.CAP_V4L2,
    "ffmpeg": cv2.CAP_FFMPEG,
    "gstreamer": cv2.CAP_GSTREAMER,
    "dshow": cv2.CAP_DSHOW,
    "msmf": cv2.CAP_MSMF,
    "avfoundation": cv2.CAP_AVFOUNDATION,
}
_V4L2_AUTO_EXPOSURE_MANUAL: Final = 1
_V4L2_AUTO_EXPOSURE_APERTURE: Final = 3
_DEVICE_STAMP_WINDOW_NS: Final = 2_000_000_000
"""A buffer timestamp within this of ``monotonic_ns()`` is taken to be in that clock."""


class OpenCVCamera:
    """Implements :class:`rigs.rig.Camera`; ``width``/``height``/``fps`` are what it gives."""

    def __init__(self, config: CameraConfig) -> None:
        self.config = config
        self.width = config.width
        self.height = config.height
        self.fps = config.fps
        self.is_file = isinstance(config.source, str) and Path(config.source).is_file()
        self.info: dict[str, Any] = {}
        """What the device reported after configuration (recorded with the trial)."""
        self._cap: cv2.VideoCapture | None = None
        self._resize = False
        self._next_due_ns = 0
        self._previous_stamp_ns = 0
        self.missed_frames = 0
        """Frames lost so far: live, estimated from gaps between buffer timestamps; a video
        file, schedule slots skipped because reading fell more than a frame behind."""
        self._encode_params = [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality]

    @property
    def name(self) -> str:
        return f"camera {self.config.source!r}"

    def connect(self) -> None:
        if self._cap is not None:
            return
        cfg = self.config
        with _quiet_opencv():
            cap = cv2.VideoCapture(cfg.source, _BACKENDS[cfg.backend])
        if not cap.isOpened():
            cap.release()
            hint = "no such file or device" if not self.is_file else "not a video OpenCV can read"
            raise DeviceError(f"{self.name}: cannot open ({hint}; check [camera] source)")
        self._cap = cap
        try:
            if not self.is_file:
                self._configure(cap)
            self._read_back(cap)
        except BaseException:
            self.close()
            raise

    def start(self) -> None:
        """Begin a stream: a video file is paced from now."""
        self._next_due_ns = time.monotonic_ns()
        self._previous_stamp_ns = 0

    def read(self) -> tuple[np.ndarray, int] | None:
        """The next frame (BGR, configured size) and its capture time (monotonic ns), or None
        when none came (a live camera hiccup; the rig's watchdog judges persistent silence)."""
        cap = self._cap
        if cap is None:
            raise DeviceError(f"{self.name}: not connected")
        if self.is_file:
            return self._read_file(cap)
        if not cap.grab():
            time.sleep(0.005)
            return None
        grabbed_ns = time.monotonic_ns()
        ok, frame = cap.retrieve()
        if not ok or frame is None:
            return None
        stamp_ns = int(cap.get(cv2.CAP_PROP_POS_MSEC) * 1e6)
        if abs(stamp_ns - grabbed_ns) > _DEVICE_STAMP_WINDOW_NS:
            stamp_ns = grabbed_ns
        if self._previous_stamp_ns:
            periods = (stamp_ns - self._previous_stamp_ns) * self.fps / 1e9
            if periods > 1.5:
                self.missed_frames += round(periods) - 1
        self._previous_stamp_ns = stamp_ns
        return frame, stamp_ns

    def encode(self, frame: np.ndarray) -> bytes:
        """JPEG at ``jpeg_quality``."""
        ok, buf = cv2.imencode(".jpg", frame, self._encode_params)
        if not ok:
            raise DeviceError(f"{self.name}: JPEG encoding failed for a {frame.shape} frame")
        return buf.tobytes()

    def close(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()

    # -- helpers -------------------------------------------------------------------------------

    def _configure(self, cap: cv2.VideoCapture) -> None:
        cfg = self.config
        if cfg.fourcc:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*cfg.fourcc))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.height)
        cap.set(cv2.CAP_PROP_FPS, cfg.fps)
        if cfg.exposure is None:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, _V4L2_AUTO_EXPOSURE_APERTURE)
        else:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, _V4L2_AUTO_EXPOSURE_MANUAL)
            cap.set(cv2.CAP_PROP_EXPOSURE, cfg.exposure)

    def _read_back(self, cap: cv2.VideoCapture) -> None:
        cfg = self.config
        ok, frame = cap.read()
        if not ok or frame is None:
            raise DeviceError(f"{self.name}: opened but delivers no frames")
        height, width = frame.shape[:2]
        reported_fps = float(cap.get(cv2.CAP_PROP_FPS))
        self.info = {
            "backend": cap.getBackendName(),
            "source_kind": "file" if self.is_file else "live",
            "delivered_width": width,
            "delivered_height": height,
            "reported_fps": reported_fps,
            "reported_exposure": float(cap.get(cv2.CAP_PROP_EXPOSURE)),
        }
        if self.is_file:
            self._resize = (width, height) != (cfg.width, cfg.height)
            self.fps = cfg.fps
            cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
        else:
            if (width, height) != (cfg.width, cfg.height):
                raise DeviceError(
                    f"{self.name}: delivers {width}x{height}, the config asks for "
                    f"{cfg.width}x{cfg.height}; set [camera] width/height to a mode it supports "
                    f"(v4l2-ctl --list-formats-ext)"
                )
            self.fps = reported_fps if reported_fps > 0 else cfg.fps
        self.width, self.height = cfg.width, cfg.height

    def _read_file(self, cap: cv2.VideoCapture) -> tuple[np.ndarray, int] | None:
        delay_ns = self._next_due_ns - time.monotonic_ns()
        if delay_ns > 0:
            time.sleep(min(delay_ns, 50_000_000) / 1e9)
            if self._next_due_ns > time.monotonic_ns():
                return None  # still early: let the thread check for a stop request
        ok, frame = cap.read()
        if not ok and self.config.loop:
            cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, frame = cap.read()
        if not ok or frame is None:
            raise DeviceError(f"{self.name}: end of the video file (set loop = true to repeat)")
        stamp_ns = time.monotonic_ns()
        period_ns = round(1e9 / self.fps)
        # Keep the schedule (one late frame is caught up on); slots further behind are lost.
        skipped = max(0, (stamp_ns - self._next_due_ns) // period_ns - 1)
        self.missed_frames += skipped
        self._next_due_ns += (skipped + 1) * period_ns
        if self._resize:
            frame = cv2.resize(frame, (self.width, self.height), interpolation=cv2.INTER_AREA)
        return frame, stamp_ns


@contextlib.contextmanager
def _quiet_opencv() -> Iterator[None]:
    """OpenCV prints a WARN line for each backend that cannot open a source; we say it once."""
    previous = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(previous)
