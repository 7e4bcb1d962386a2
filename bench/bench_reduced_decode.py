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
import glob
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch

from labeling.contract import JPEG_QUALITY, fit_image
from schemas import topics as T
from schemas.log import open_log
from training.checkpoint import load_checkpoint
from training.inference import predict_batch
from training.preprocess import resize_size_for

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
    side = resize_size_for(info.input_size)
    frames: list[bytes] = []
    truth: list[float] = []
    for p in paths:
        log = open_log(Path(p))
        gt = [(m.log_time_ns, m.message.volume_ml) for m in log.messages([T.GROUND_TRUTH])]
        gt_t = np.array([t for t, _ in gt], dtype=np.float64)
        gt_v = np.array([v for _, v in gt], dtype=np.float64)
        for m in log.messages([T.CAMERA]):
            frames.append(bytes(m.message.data))
            truth.append(float(np.interp(m.log_time_ns, gt_t, gt_v)) if gt else np.nan)
    keep = slice(None, None, max(1, len(frames) // args.frames))
    frames, volumes = frames[keep][: args.frames], np.asarray(truth[keep][: args.frames])

    def fitted(jpeg: bytes, reduced: bool) -> np.ndarray:
        flag = cv2.IMREAD_REDUCED_COLOR_2 if reduced else cv2.IMREAD_COLOR
        bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), flag)
        region = [v // 2 for v in roi] if reduced else roi
        return fit_image(bgr, size=stored, fit=info.image_fit, roi_px=region)

    def stored_jpeg(jpeg: bytes) -> bytes:
        ok, enc = cv2.imencode(
            ".jpg", fitted(jpeg, False), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
        )
        assert ok
        return enc.tobytes()

    def prepared(f: Callable[[bytes], np.ndarray]) -> list[np.ndarray]:
        return [cv2.resize(f(b), (side, side), interpolation=cv2.INTER_AREA) for b in frames]

    times = {}
    for name, reduced in (("full decode", False), ("reduced decode (1/2)", True)):
        t0 = time.perf_counter()
        prepared(lambda b, r=reduced: fitted(b, r))
        times[name] = (time.perf_counter() - t0) / len(frames) * 1e3
    full = prepared(lambda b: fitted(b, False))
    reduced = prepared(lambda b: fitted(b, True))
    via_store = prepared(lambda b: cv2.imdecode(np.frombuffer(stored_jpeg(b), np.uint8), 1))
    d_red = float(
        np.mean(
            [
                np.abs(a.astype(int) - c.astype(int)).mean()
                for a, c in zip(full, reduced, strict=True)
            ]
        )
    )
    d_sto = float(
        np.mean(
            [
                np.abs(a.astype(int) - c.astype(int)).mean()
                for a, c in zip(full, via_store, strict=True)
            ]
        )
    )
    with torch.no_grad():
        v_full, _ = predict_batch(model, info, [fitted(b, False) for b in frames], None)
        v_red, _ = predict_batch(model, info, [fitted(b, True) for b in frames], None)
        v_sto, _ = predict_batch(model, info, [stored_jpeg(b) for b in frames], None)
    print(
        f"{len(frames)} camera frames from {len(paths)} logs; model {args.model} "
        f"({info.input_size} px, region {roi}, stored {stored[1]} x {stored[0]})"
    )
    for name, ms in times.items():
        print(f"  {name}: {ms:.2f} ms a frame")
    print(f"  reduced / full time: {times['reduced decode (1/2)'] / times['full decode']:.2f}")
    print(
        f"  pixels, mean |full - reduced|: {d_red:.2f}; |full - stored JPEG| (training's): {d_sto:.2f}"
    )
    for name, v in (("reduced decode", v_red), ("stored JPEG", v_sto)):
        dv = np.abs(v - v_full)
        print(f"  estimates, |full - {name}|: mean {dv.mean():.3f} ml, largest {dv.max():.2f} ml")
    known = np.isfinite(volumes) & (volumes > 1.0)  # the cup holds liquid: the level is seen
    if known.any():
        maes = {
            name: float(np.mean(np.abs(v[known] - volumes[known])))
            for name, v in (("full", v_full), ("reduced", v_red), ("stored JPEG", v_sto))
        }
        print(
            f"  error against the logged ground truth ({int(known.sum())} frames with liquid): "
            + ", ".join(f"{k} {m:.2f} ml" for k, m in maes.items())
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
