"""JPEG decoding: simplejpeg (what the code uses) against OpenCV's ``imdecode``, in one run.

Every camera frame the product reads is decoded: ``vt-label`` decodes each logged 640 x 480
frame before fitting and re-encoding it, training decodes the stored 256 x 256 JPEG of every
pair each epoch, and ``vt-replay`` / ``vt-fill`` decode each frame an estimate uses. Both
decoders are libjpeg-turbo with its accurate DCT and upsampling; this measures, on the same
frames in the same run, the time per frame of each (OpenCV's with the BGR -> RGB conversion the
code needed after it; the two decoders' passes interleaved), checks that the pixels are identical, and times the whole preparation of
a frame for a 64-px model cut to the camera region (``training.inference.model_image``: decode,
cut, fit to 256 x 256, resize to 73, crop 64) with each decoder.

Frames: a simulated fill recorded by the recorder (seed 3, to 80 ml at 10 ml/s), and their
stored versions (``labeling.images.reencode_jpeg`` with the log's camera region, quality 90, as
``vt-label`` stores them). One thread (OpenCV single-threaded). Run:
``.venv/bin/python bench/bench_decode.py`` (under a minute).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2
import numpy as np

from bench.bench_replay import record_fill
from labeling.contract import IMAGE_SIZE, JPEG_QUALITY, decode_jpeg
from labeling.images import reencode_jpeg
from schemas import topics as T
from schemas.log import open_log
from training.inference import model_image
from training.presets import cpu
from training.runtimes import fresh_model


def _opencv_rgb(data: bytes) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def per_frame_ms(
    calls: tuple[Callable[[bytes], object], ...], frames: list[bytes], repeats: int
) -> list[float]:
    """Each call's median over ``repeats`` passes of its mean time per frame, ms; the calls'
    passes interleaved, so that a busy moment of a shared machine falls on all of them."""
    for call in calls:
        for data in frames[:8]:
            call(data)  # warm-up
    passes: list[list[float]] = [[] for _ in calls]
    for _ in range(repeats):
        for call, times in zip(calls, passes, strict=True):
            t0 = time.perf_counter()
            for data in frames:
                call(data)
            times.append((time.perf_counter() - t0) / len(frames) * 1e3)
    return [float(np.median(times)) for times in passes]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=9, help="passes over the frames (median)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    print(f"{os.cpu_count()} CPUs, load average {', '.join(f'{v:.1f}' for v in os.getloadavg())}")
    with tempfile.TemporaryDirectory() as tmp:
        log = open_log(record_fill(Path(tmp), fill_to_ml=80.0))
        frames = [bytes(m.message.data) for m in log.messages([T.CAMERA])]
        roi = log.metadata.camera_roi_px
    stored = [
        s
        for f in frames
        if (s := reencode_jpeg(f, size=IMAGE_SIZE, fit="squash", quality=JPEG_QUALITY, roi_px=roi))
    ]
    for data in frames + stored:  # the same pixels, or the comparison means nothing
        if not np.array_equal(decode_jpeg(data, channels="RGB"), _opencv_rgb(data)):
            raise SystemExit("simplejpeg and OpenCV decoded a frame differently")
    _model, info = fresh_model(cpu().input_size)
    info = replace(info, image_roi_px=roi)

    def old_prepare(data: bytes) -> object:  # OpenCV's decode, then the same preparation
        return model_image(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), info)

    rows = [
        ("decode a logged 640 x 480 frame", _opencv_rgb, lambda d: decode_jpeg(d, channels="RGB"), frames),
        ("decode a stored 256 x 256 pair image", _opencv_rgb, lambda d: decode_jpeg(d, channels="RGB"), stored),
        ("prepare a logged frame for a 64-px model (camera region)", old_prepare, lambda d: model_image(d, info), frames),
    ]  # fmt: skip
    print(
        f"{len(frames)} logged frames ({np.mean([len(f) for f in frames]) / 1e3:.0f} kB), "
        f"{len(stored)} stored ({np.mean([len(s) for s in stored]) / 1e3:.1f} kB), region {roi}; "
        "pixels identical\n"
    )
    print("| per frame, ms | OpenCV imdecode | simplejpeg | ratio |")
    print("|---|---:|---:|---:|")
    for what, old, new, data in rows:
        a, b = per_frame_ms((old, new), data, args.repeats)
        print(f"| {what} | {a:.3f} | {b:.3f} | {b / a:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
