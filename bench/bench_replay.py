"""The estimator's latency against the tactile period and the FLOP bound; replay real-time factor.

Measured in one run, on the machine it runs on:

- matmul throughput: fp32 GEMM (1024 x 1024 x 1024) on the estimator's threads, GFLOP/s, the
  rate the convolutions' arithmetic could at best go at;
- the model's FLOP count at the paper preset's input size (224 px, fused multi-task ResNet-34,
  counted with ``torch.utils.flop_counter``), hence its FLOP-bound time;
- estimator latency (``replay.estimator.Estimator.estimate``: JPEG decode, the shared evaluation
  preprocessing, inference) on a 640 x 480 camera frame of the simulated rig, p50 / p99 over
  ``--steps`` calls after a warm-up, with the paper preset's settings (fp32, channels-last) and
  with the ``cpu`` preset's (96 px, bf16 autocast);
- against the 100 ms tactile period and the FLOP bound;
- replay real-time factor (log seconds per wall second) of ``vt-replay``'s loop on a simulated
  fill, without and with the Rerun recording, against reading and decoding the same log alone.

The weights are freshly initialised (latency does not depend on their values); the checkpoint
goes through ``save_checkpoint`` / ``Estimator.load`` like a trained one. Run:
``.venv/bin/python bench/bench_replay.py`` (about a minute; ``--threads``, ``--steps``).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from labeling.contract import IMAGE_SIZE, n_classes
from recorder.batch import run_batch
from recorder.config import RecordConfig
from replay.controllers import GraspPlans
from replay.estimator import Estimator
from replay.pipeline import Pipeline
from replay.replayer import replay_log
from replay.views import ReplayView, ViewTarget
from schemas import topics as T
from schemas.log import open_log
from schemas.metadata import MAX_VOLUME_ML
from training.checkpoint import ModelInfo, save_checkpoint
from training.model import ModelConfig, build_model
from training.preprocess import IMAGE_MEAN, IMAGE_STD, prepare_image, resize_size_for

PERIOD_MS = 100.0


def matmul_gflops(threads: int, *, n: int = 1024, repeats: int = 30) -> tuple[float, float]:
    """(median, best) fp32 GEMM rate in GFLOP/s on ``threads`` threads."""
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(3):
        a @ b
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    flop = 2 * n**3
    return flop / float(np.median(times)) / 1e9, flop / min(times) / 1e9


def make_checkpoint(folder: Path, *, input_size: int, bf16: bool, channels_last: bool) -> Path:
    cfg = ModelConfig("fused", "multi", n_classes(MAX_VOLUME_ML))
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    info = ModelInfo(
        config=cfg,
        variant="fused-multi",
        input_size=input_size,
        resize_size=resize_size_for(input_size),
        stored_size=IMAGE_SIZE,
        image_fit="squash",
        tactile_mean=[0.0] * 27,
        tactile_std=[1.0] * 27,
        bin_width_ml=10.0,
        max_volume_ml=MAX_VOLUME_ML,
        label_rule="bench",
        image_mean=IMAGE_MEAN,
        image_std=IMAGE_STD,
        autocast_bf16=bf16,
        channels_last=channels_last,
        preset="bench",
    )
    path = folder / f"fused-{input_size}{'-bf16' if bf16 else ''}.ckpt"
    save_checkpoint(path, model, info)
    return path


def model_gflop(input_size: int) -> float:
    model = build_model(ModelConfig("fused", "multi", n_classes(MAX_VOLUME_ML))).eval()
    counter = FlopCounterMode(display=False)
    with counter, torch.inference_mode():
        model(torch.zeros(1, 3, input_size, input_size), torch.zeros(1, 27))
    return counter.get_total_flops() / 1e9


def latency_ms(est: Estimator, jpeg: bytes, tactile: np.ndarray, steps: int) -> np.ndarray:
    for _ in range(10):
        est.estimate(jpeg, tactile, input_time_ns=0)
    return np.array(
        [est.estimate(jpeg, tactile, input_time_ns=0).latency_ns / 1e6 for _ in range(steps)]
    )


def preprocess_ms(est: Estimator, jpeg: bytes, steps: int) -> float:
    """The preprocessing alone (decode, fit, resize, crop), the part that is not inference."""
    info = est.info
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        prepare_image(
            jpeg, input_size=info.input_size, stored_size=info.stored_size, image_fit=info.image_fit
        )
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1e3


def read_only_s(path: Path) -> float:
    t0 = time.perf_counter()
    log = open_log(path)
    for _ in log.messages():
        pass
    return time.perf_counter() - t0


def replay_s(path: Path, est: Estimator, *, rrd: Path | None) -> float:
    log = open_log(path)
    pipeline = Pipeline(est, target_ml=log.metadata.target_volume_ml, plans=GraspPlans.around(4.0))
    view = ReplayView(ViewTarget(rrd=rrd), recording_name="bench", strict=True)
    t0 = time.perf_counter()
    replay_log(log, pipeline, view=view)
    view.close()
    return time.perf_counter() - t0


def _load() -> str:
    return "load average " + ", ".join(f"{v:.1f}" for v in os.getloadavg())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[2, 1])
    parser.add_argument("--steps", type=int, default=60)
    args = parser.parse_args()
    print(f"{os.cpu_count()} CPUs, {_load()}")

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        run_batch(
            RecordConfig(
                out=root / "raw", rig="sim", trials=1, seed=3, fill_to_ml=40, flow_ml_s=10,
                hold_s=1.0, quiet=True,
            )
        )  # fmt: skip
        log_path = root / "raw" / "trial_0000.mcap"
        log = open_log(log_path)
        jpeg = bytes(next(log.messages([T.CAMERA])).message.data)
        tactile = np.asarray(next(log.messages([T.TACTILE])).message.flux_ut, np.float32)
        span_s = (log.end_time_ns - log.start_time_ns) / 1e9
        presets = (
            ("paper", 224, False, True, "224 px, fp32, channels-last"),
            ("cpu", 96, True, True, "96 px, bf16 autocast, channels-last"),
        )
        ckpts = {
            name: make_checkpoint(root, input_size=size, bf16=bf16, channels_last=cl)
            for name, size, bf16, cl, _ in presets
        }
        estimators: dict[tuple[str, int], Estimator] = {}
        p50s: dict[int, float] = {}
        for threads in args.threads:
            median, best = matmul_gflops(threads)
            print(
                f"\n{threads} thread(s): fp32 matmul 1024^3 {median:.0f} GFLOP/s median, "
                f"{best:.0f} best ({_load()})"
            )
            for name, size, _, _, what in presets:
                est = Estimator.load(ckpts[name], threads=threads)
                estimators[(name, threads)] = est
                lat = latency_ms(est, jpeg, tactile, args.steps)
                prep = preprocess_ms(est, jpeg, args.steps)
                gflop = model_gflop(size)
                bound_ms = gflop / median * 1e3
                p50, p99 = np.percentile(lat, [50, 99])
                if name == "paper":
                    p50s[threads] = float(p50)
                print(
                    f"  {name} preset ({what}): {gflop:.2f} GFLOP, fp32 FLOP bound "
                    f"{bound_ms:.1f} ms; estimator p50 {p50:.1f} ms, p99 {p99:.1f} ms "
                    f"(preprocessing {prep:.1f} ms); p99 / 100 ms period {p99 / PERIOD_MS:.2f}; "
                    f"p50 / FLOP bound {p50 / bound_ms:.2f}"
                )

        read_s = read_only_s(log_path)
        threads = min(p50s, key=lambda t: p50s[t])  # the faster setting in this run
        print(
            f"\nreplay of a simulated fill ({span_s:.1f} s of log, {threads} thread(s), the "
            f"faster setting above); reading "
            f"and decoding it alone: {read_s:.2f} s = {span_s / read_s:.0f}x real time"
        )
        for name in ("paper", "cpu"):
            est = estimators[(name, threads)]
            torch.set_num_threads(threads)
            plain = replay_s(log_path, est, rrd=None)
            viewed = replay_s(log_path, est, rrd=root / f"bench-{name}.rrd")
            print(
                f"  {name} preset model: {span_s / plain:.1f}x real time ({plain:.2f} s); "
                f"with the Rerun recording {span_s / viewed:.1f}x ({viewed:.2f} s) ({_load()})"
            )


if __name__ == "__main__":
    main()
