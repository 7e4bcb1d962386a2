"""Small, fully valid trial logs written with the real writer, for tests of the format and reader.

Not a simulator: fixed patterns at the nominal rates, enough to exercise every topic.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from recorder.writer import TrialWriter
from schemas import topics as T
from schemas.messages import (
    CompressedImage,
    GripperState,
    PumpState,
    TactileFrame,
    TrialEvent,
    VolumeSample,
)
from schemas.metadata import TrialMetadata, TrialOutcome

START_NS = 1_767_225_600_000_000_000  # 2026-01-01T00:00:00Z


def _jpeg(i: int, size: tuple[int, int] = (64, 48)) -> bytes:
    w, h = size
    img = np.full((h, w, 3), 40, np.uint8)
    cv2.rectangle(img, (10, h - 5 - (i % (h - 10))), (w - 10, h - 5), (200, 120, 60), -1)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    assert ok
    return buf.tobytes()


def write_trial_log(
    path: Path,
    *,
    seconds: float = 3.0,
    trial_id: str = "trial_0000",
    volume_ml: float = 42.0,
    flush_interval_s: float = 0.25,
    close: bool = True,
) -> list[tuple[str, int]]:
    """Write a static trial of ``seconds``; returns (topic, log_time_ns) of every message."""
    meta = TrialMetadata(
        trial_id=trial_id,
        rig="sim",
        scenario="static",
        premeasured_volume_ml=volume_ml,
        seed=7,
        start_time_ns=START_NS,
    )
    written: list[tuple[str, int]] = []
    w = TrialWriter(path, meta, flush_interval_s=flush_interval_s, fsync=False)

    def put(topic: str, msg: object, t: int) -> None:
        w.write(topic, msg, log_time_ns=t, publish_time_ns=t)  # type: ignore[arg-type]
        written.append((topic, t))

    steps = round(seconds * 30)
    phase_at = {j * steps // len(T.PHASES): phase for j, phase in enumerate(T.PHASES)}
    for i in range(steps):
        t = START_NS + i * 1_000_000_000 // 30
        if i in phase_at:
            event = TrialEvent(event_time_ns=t, kind=TrialEvent.PHASE, phase=phase_at[i])
            put(T.EVENTS, event, t)
        put(
            T.CAMERA,
            CompressedImage(frame_id="camera", format="jpeg", data=_jpeg(i)),
            t,
        )
        if i % 3 == 0:
            k = i // 3
            flux = [float(10 * c + 0.1 * k) for c in range(27)]
            put(
                T.TACTILE,
                TactileFrame(capture_time_ns=t, sensor_id="skin0", sequence=k, flux_ut=flux),
                t + 1000,
            )
            put(
                T.GRIPPER_STATE,
                GripperState(capture_time_ns=t, position_m=0.05, force_n=3.0),
                t + 2000,
            )
            put(
                T.GROUND_TRUTH,
                VolumeSample(sample_time_ns=t, volume_ml=volume_ml, source=VolumeSample.SIMULATOR),
                t + 3000,
            )
        if i == 0:
            put(T.PUMP_STATE, PumpState(capture_time_ns=t, on=False, commanded_flow_ml_s=5.0), t)
    if close:
        w.close(TrialOutcome(status="complete", final_measured_volume_ml=volume_ml))
    else:
        w.abandon()
    return written
