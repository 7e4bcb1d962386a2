"""Decoding camera frames at a reduced scale: the time it saves against what it moves.

A replay with the ``cpu`` preset's 64-px model spends most of its non-network time preparing
camera frames (decode the 640 x 480 JPEG, cut the camera region, fit it to the stored size,
resize; ``training.preprocess.prepare_image``). libjpeg can decode at 1/2 scale in the DCT
domain (``cv2.IMREAD_REDUCED_COLOR_2``), several times cheaper, and a 64-px input needs far fewer
pixels than the full frame has. This measures, in one run on the same frames:

- the preparation time per frame, full decode against reduced decode (region and fit scaled);
- the mean absolute difference of the prepared pixels (uint8), against the difference the
  replay already has from what training saw (the labeler stores the fitted region as a
  quality-90 JPEG, which training decodes);
- what it moves in a checkpoint's estimates: the mean and largest absolute change of the
  volumes (ml) the checkpoint's network gives for the same frames, the image alone (a
  vision-only model, the most sensitive to pixels), and each path's mean absolute error
  against the logs' ground truth (an inference path may cost at most 0.1 ml of it). Use logs
  the model did not train on for the error.

Inputs: fill logs with camera frames and a vision-only checkpoint with an image region. The
defaults are a ``make demo`` run's: its closed-loop fills (worlds its models never saw) and its
vision-only model::

    .venv/bin/python bench/bench_reduced_decode.py
    .venv/bin/python bench/bench_reduced_decode.py --logs 'runs/demo/fills/*.mcap' \\
        --model runs/demo/train/vision-multi/model.ckpt --frames 2000
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch

from labeling.contract import JPEG_QUALITY
from labeling.images import reencode_jpeg
from replay.player import ground_truth_at, ground_truth_series
from schemas import topics as T
from schemas.log import open_log
from training.checkpoint import load_checkpoint
from training.inference import model_image, predict_batch

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--logs", default=str(ROOT / "runs/demo/fills/*.mcap"), help="glob")
    ap.add_argument("--model", type=Path, default=ROOT / "runs/demo/train/vision-multi/model.ckpt")
    ap.add_argument("--frames", type=int, default=300, help="camera frames to use (default 300)")
    args = ap.parse_args(argv)
    paths = sorted(glob.glob(args.logs))
    if not paths or not args.model.is_file():
        given = sys.argv[1:] if argv is None else argv
        defaults = not any(a.split("=")[0] in ("--logs", "--model") for a in given)
        if defaults:  # `make bench` on a machine without a demo run: nothing to measure
            print("bench_reduced_decode: skipped, no `make demo` run under runs/demo")
            return 0
        print("bench_reduced_decode: needs fill logs and a checkpoint", file=sys.stderr)
        return 2
    model, info = load_checkpoint(args.model)
    if info.image_roi_px is None:
        print("bench_reduced_decode: the checkpoint has no image region", file=sys.stderr)
        return 2
    roi = [int(v) for v in info.image_roi_px]
    stored = (int(info.stored_size[0]), int(info.stored_size[1]))
    # the same checkpoint geometry with the region in half-scale pixels: model_image and
    # predict_batch then cut and fit a half-scale decode as they do a full one
    half_info = dataclasses.replace(info, image_roi_px=[v // 2 for v in roi])
    frames: list[bytes] = []
    truth: list[np.ndarray] = []
    for p in paths:
        log = open_log(Path(p))
        cams = [(m.log_time_ns, bytes(m.message.data)) for m in log.messages([T.CAMERA])]
        frames += [jpeg for _, jpeg in cams]
        times = np.asarray([t for t, _ in cams], dtype=np.int64)
        truth.append(ground_truth_at(times, *ground_truth_series(log)))
    keep = slice(None, None, max(1, len(frames) // args.frames))
    frames, volumes = frames[keep][: args.frames], np.concatenate(truth)[keep][: args.frames]

    def half(jpeg: bytes) -> np.ndarray:
        """The frame decoded at 1/2 scale in the DCT domain, BGR."""
        return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_REDUCED_COLOR_2)

    def stored_jpeg(jpeg: bytes) -> bytes:
        """The frame as the labeler stores it (what training decodes)."""
        out = reencode_jpeg(jpeg, size=stored, fit=info.image_fit, quality=JPEG_QUALITY, roi_px=roi)
        assert out is not None
        return out

    inputs: dict[str, Callable[[bytes], bytes | np.ndarray]] = {
        "full": lambda b: b,  # what the estimator and the replay run
        "reduced": half,
        "stored JPEG": stored_jpeg,
    }
    geometry = {"full": info, "reduced": half_info, "stored JPEG": info}
    times_ms = {}
    for name in ("full", "reduced"):
        t0 = time.perf_counter()
        for b in frames:
            model_image(inputs[name](b), geometry[name])
        times_ms[name] = (time.perf_counter() - t0) / len(frames) * 1e3
    px = {
        k: torch.stack([model_image(inputs[k](b), geometry[k]) for b in frames]).to(torch.int16)
        for k in inputs
    }
    with torch.no_grad():
        vol = {
            k: predict_batch(model, geometry[k], [inputs[k](b) for b in frames], None)[0]
            for k in inputs
        }
    print(
        f"{len(frames)} camera frames from {len(paths)} logs; model {args.model} "
        f"({info.input_size} px, region {roi}, stored {stored[1]} x {stored[0]})"
    )
    print(f"  full decode: {times_ms['full']:.2f} ms a frame (training.inference.model_image)")
    print(f"  reduced decode (1/2): {times_ms['reduced']:.2f} ms a frame")
    print(f"  reduced / full time: {times_ms['reduced'] / times_ms['full']:.2f}")

    def pixel_diff(k: str) -> float:
        return float((px[k] - px["full"]).abs().float().mean())

    print(
        f"  model input pixels, mean |full - reduced|: {pixel_diff('reduced'):.2f}; "
        f"|full - stored JPEG| (training's): {pixel_diff('stored JPEG'):.2f}"
    )
    for k in ("reduced", "stored JPEG"):
        dv = np.abs(vol[k] - vol["full"])
        print(f"  estimates, |full - {k}|: mean {dv.mean():.3f} ml, largest {dv.max():.2f} ml")
    known = np.isfinite(volumes) & (volumes > 1.0)  # the cup holds liquid: the level is seen
    if known.any():
        maes = {k: float(np.mean(np.abs(v[known] - volumes[known]))) for k, v in vol.items()}
        print(
            f"  error against the logged ground truth ({int(known.sum())} frames with liquid): "
            + ", ".join(f"{k} {m:.2f} ml" for k, m in maes.items())
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
