"""A short video file standing in for a camera."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def write_test_video(path: str | Path, *, frames: int, width: int, height: int, fps: float) -> Path:
    """Write ``frames`` frames of a moving bar (Motion-JPEG in AVI, readable by any OpenCV
    build) and return the path. Frame ``i`` has its bar at column ``(8 i) % width``."""
    path = Path(path)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), fps, (width, height))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write {path}")
    try:
        for i in range(frames):
            image = np.full((height, width, 3), 40, np.uint8)
            x = (8 * i) % width
            image[:, x : x + 8] = (0, 200, 255)
            writer.write(image)
    finally:
        writer.release()
    return path
