"""The estimator's inference runtimes: latency on a quiet and on a loaded CPU, and accuracy.

Measured in one run, on the machine it runs on:

- the floor: the plain fused ResNet-34 + tactile head forward pass alone (batch 1, bf16
  autocast, channels-last, inputs already normalised), p50 / p99;
- the estimator's latency (``replay.estimator.Estimator.estimate``: JPEG decode of a 640 x 480
  simulated camera frame, the shared evaluation preprocessing, inference) for every runtime of
  :mod:`training.runtimes`, on 1 and 2 torch threads, as ratios to the floor of the same
  thread count;
- the same under contention: two CPU-bound busy-loop processes (one per core) started by this
  script, with scheduling variants (the load at nice 19; the estimator at nice -10, under
  SCHED_FIFO, or on a core of its own with the load pinned to the other);
- accuracy: per runtime, the held-out mean absolute error against float32 on the same weights
  (``--accuracy CKPT DATASET``, repeatable), every frame at the estimator's batch of one.

Calls are paced like the closed loop: one estimate per 100 ms tactile period (none waits when
the previous call overran). The 224 px checkpoint (``--checkpoint``) defaults to freshly
initialised weights with the paper preset's settings (latency does not depend on their values).
Run: ``.venv/bin/python bench/bench_inference.py [--checkpoint CKPT] [--accuracy CKPT DATASET]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import torch

from bench.bench_replay import frames_calibration
from labeling.contract import n_classes
from recorder.batch import run_batch
from recorder.config import RecordConfig
from replay.estimator import Estimator
from schemas import topics as T
from schemas.log import open_log
from schemas.metadata import MAX_VOLUME_ML
from training.checkpoint import load_calibrated, load_checkpoint, save_checkpoint
from training.data import load_dataset
from training.inference import model_image, predict_batch
from training.loader import spaced_rows
from training.model import ModelConfig, build_model
from training.runtime_names import RUNTIMES
from training.runtimes import build_runner, fresh_model, onnx_available

PERIOD_S = 0.100
SCHEDULES = ("none", "load-nice19", "est-nice-10", "est-fifo", "own-core", "priority-fifo")
"""How the load and the estimator are scheduled: ``est-fifo`` puts every thread of this process
under SCHED_FIFO for the whole measurement; ``priority-fifo`` is the estimator's own
``priority="fifo"`` (vt-fill ``--priority fifo``: the calling thread, during each estimate)."""


def _load() -> str:
    return "load average " + ", ".join(f"{v:.1f}" for v in os.getloadavg())


def paper_checkpoint(folder: Path, frames: list[bytes]) -> Path:
    """Freshly initialised fused multi-task weights at 224 px, fp32, channels-last, carrying
    :data:`N_CALIBRATION` of ``frames`` (evenly spaced) as its calibration images, as a
    trained checkpoint carries its training frames."""
    model, info = fresh_model(224)
    path = folder / "paper-224.ckpt"
    save_checkpoint(path, model, info, calibration=frames_calibration(frames, info))
    return path


def paced_ms(call: Callable[[], object], samples: int, *, budget_s: float) -> np.ndarray:
    """Wall time of ``call`` (ms), one call per 100 ms period after 5 warm-up calls; at most
    ``budget_s`` of calls (fewer samples when calls overrun)."""
    for _ in range(5):
        call()
    out = []
    start = next_at = time.perf_counter()
    while len(out) < samples and time.perf_counter() - start < budget_s:
        t0 = time.perf_counter()
        call()
        t1 = time.perf_counter()
        out.append((t1 - t0) * 1e3)
        next_at = max(next_at + PERIOD_S, t1)
        time.sleep(max(0.0, next_at - time.perf_counter()))
    return np.asarray(out)


def stats(ms: np.ndarray) -> dict[str, float]:
    p50, p99 = np.percentile(ms, [50, 99])
    return {
        "p50": float(p50),
        "p99": float(p99),
        "max": float(ms.max()),
        "n": int(ms.size),
        "missed": int((ms > PERIOD_S * 1e3).sum()),
    }


# -- scheduling ----------------------------------------------------------------------------------


def _tasks() -> list[int]:
    return [int(t) for t in os.listdir("/proc/self/task")]


def _set_all(policy: int, priority: int, nice: int) -> None:
    """Every thread of this process (torch's OpenMP workers too): the policy and nice value."""
    for tid in _tasks():
        try:
            os.sched_setscheduler(tid, policy, os.sched_param(priority))
            if policy == os.SCHED_OTHER:
                os.setpriority(os.PRIO_PROCESS, tid, nice)
        except (PermissionError, ProcessLookupError):
            pass


@contextmanager
def busy_load(schedule: str) -> Iterator[None]:
    """Two busy-loop processes (one per core) and ``schedule`` applied to them or to us."""
    loads = [
        subprocess.Popen([sys.executable, "-c", "while True: pass"])
        for _ in range(os.cpu_count() or 2)
    ]
    cpus = sorted(os.sched_getaffinity(0))
    try:
        time.sleep(0.5)
        if schedule == "load-nice19":
            for p in loads:
                os.setpriority(os.PRIO_PROCESS, p.pid, 19)
        elif schedule == "est-nice-10":
            _set_all(os.SCHED_OTHER, 0, -10)
        elif schedule == "est-fifo":
            _set_all(os.SCHED_FIFO, 10, 0)
        elif schedule == "own-core":
            for p in loads:
                os.sched_setaffinity(p.pid, cpus[1:] or cpus)
            os.sched_setaffinity(0, cpus[:1])
        yield
    finally:
        _set_all(os.SCHED_OTHER, 0, 0)
        os.sched_setaffinity(0, cpus)
        for p in loads:
            p.kill()
            p.wait()


# -- the measured calls --------------------------------------------------------------------------


def sim_frame(root: Path) -> tuple[bytes, np.ndarray, list[bytes]]:
    """A 640 x 480 camera frame JPEG, a tactile frame and every camera frame of a simulated
    fill (the fresh checkpoint's calibration images)."""
    run_batch(
        RecordConfig(
            out=root / "raw", rig="sim", trials=1, seed=3, fill_to_ml=40, flow_ml_s=10,
            hold_s=0.5, quiet=True,
        )
    )  # fmt: skip
    log = open_log(root / "raw" / "trial_0000.mcap")
    frames = [bytes(m.message.data) for m in log.messages([T.CAMERA])]
    tactile = np.asarray(next(log.messages([T.TACTILE])).message.flux_ut, np.float32)
    return frames[len(frames) // 2], tactile, frames


def floor_call(threads: int) -> Callable[[], object]:
    """The plain forward pass: fused ResNet-34 + tactile head, batch 1, bf16, channels-last."""
    torch.set_num_threads(threads)
    model = build_model(ModelConfig("fused", "multi", n_classes(MAX_VOLUME_ML))).eval()
    model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    image = torch.randn(1, 3, 224, 224).contiguous(memory_format=torch.channels_last)
    tactile = torch.randn(1, 27)

    def call() -> object:
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
            return model(image, tactile)

    return call


def estimator_call(
    ckpt: Path,
    runtime: str,
    threads: int,
    jpeg: bytes,
    tactile: np.ndarray,
    priority: str = "normal",
) -> tuple[Callable[[], object], float]:
    """``Estimator.estimate`` on the frame, and the seconds its load (runtime build) took."""
    t0 = time.perf_counter()
    est = Estimator.load(ckpt, threads=threads, runtime=runtime, priority=priority)
    built = time.perf_counter() - t0
    baseline = np.zeros(27, np.float32)

    def call() -> object:
        return est.estimate(jpeg, tactile, input_time_ns=0, baseline_ut=baseline, grip_force_n=5.0)

    return call, built


def runtimes() -> list[str]:
    names = list(RUNTIMES)
    if not onnx_available():
        print("onnx: onnx / onnxruntime not installed, skipped")
        names.remove("onnx")
    return names


# -- accuracy ------------------------------------------------------------------------------------


def accuracy(
    ckpt: Path, dataset: Path, names: list[str], *, frames: int, calib: int, trials: int | None
) -> dict:
    """Held-out MAE per runtime and its difference to fp32, every frame at batch 1.

    A trial the checkpoint was trained on is skipped by id (``runs/...`` checkpoints record
    their dataset; a dataset other than the training one is held out whole). int8 is
    calibrated on the checkpoint's own calibration images; a checkpoint without them (from
    before they were stored) on the first frames of the skipped (training) trials, else the
    first rows."""
    data = load_dataset(dataset)
    _, info, stored = load_calibrated(ckpt)
    groups = data.rows_by_trial()
    same = data.manifest_sha256 == info.dataset_sha256
    held = (groups[1::2] if same else groups)[:trials]
    rows = spaced_rows(held, frames_per_trial=frames)
    train_rows = np.concatenate(groups[0::2])[:calib] if same else rows[:calib]
    p = data.pairs
    calibration = (
        stored
        if stored is not None
        else torch.stack([model_image(p.image_jpeg[r], info) for r in train_rows])
    )
    preds: dict[str, np.ndarray] = {}
    result: dict[str, Any] = {
        "checkpoint": str(ckpt),
        "dataset": str(dataset),
        "held_out": "odd-numbered trials" if same else "another dataset (all trials)",
        "frames": int(rows.size),
        "input_size": info.input_size,
        "calibration": "the checkpoint's" if stored is not None else f"{len(train_rows)} rows",
        "runtimes": {},
    }
    for name in names:
        model, info = load_checkpoint(ckpt)
        runner = build_runner(model, info, name, calibration=calibration)
        out = np.empty(rows.size)
        for i, r in enumerate(rows):
            grip = None if p.grip_force_n is None else [float(p.grip_force_n[r])]
            out[i] = predict_batch(
                model,
                info,
                [p.image_jpeg[r]],
                p.tactile_ut[r : r + 1],
                baseline_ut=p.tactile_baseline_ut[r : r + 1],
                grip_force_n=grip,
                runner=runner,
            )[0][0]
        preds[name] = out
        mae = float(np.mean(np.abs(out - p.volume_ml[rows])))
        ref = preds.get("fp32", out)
        result["runtimes"][name] = {
            "mae_ml": mae,
            "mae_minus_fp32_ml": mae - float(np.mean(np.abs(ref - p.volume_ml[rows]))),
            "max_abs_diff_to_fp32_ml": float(np.max(np.abs(out - ref))),
        }
        r_ = result["runtimes"][name]
        print(
            f"  {name:9s} MAE {mae:6.2f} ml; minus fp32 {r_['mae_minus_fp32_ml']:+.3f} ml; "
            f"largest |difference| to fp32 {r_['max_abs_diff_to_fp32_ml']:.3f} ml",
            flush=True,
        )
    return result


# -- main ----------------------------------------------------------------------------------------


def _row(label: str, s: dict[str, float], floor: dict[str, float] | None) -> str:
    ratio = (
        ""
        if floor is None
        else f"  x floor {s['p50'] / floor['p50']:.2f} / {s['p99'] / floor['p99']:.2f}"
    )
    return (
        f"  {label:32s} p50 {s['p50']:7.1f} ms  p99 {s['p99']:7.1f} ms  max {s['max']:7.1f}  "
        f"missed {s['missed']:3d}/{s['n']}{ratio}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, help="224 px checkpoint (default: fresh)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--samples", type=int, default=100, help="calls per measurement")
    parser.add_argument("--runtimes", nargs="+", help="default: every one installed")
    parser.add_argument("--load-runtimes", nargs="+", help="under load (default: all measured)")
    parser.add_argument("--schedule-runtime", help="the scheduling variants' runtime")
    parser.add_argument(
        "--schedules", nargs="+", default=list(SCHEDULES[1:]), choices=SCHEDULES[1:]
    )
    parser.add_argument("--skip", nargs="*", default=[], choices=("quiet", "load", "accuracy"))
    parser.add_argument(
        "--accuracy", nargs=2, action="append", default=[], metavar=("CKPT", "DATASET")
    )
    parser.add_argument("--frames", type=int, default=2, help="held-out frames per trial")
    parser.add_argument("--trials", type=int, help="held-out trials (default: all)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    names = args.runtimes or runtimes()
    report: dict[str, Any] = {"cpus": os.cpu_count(), "runs": {}, "accuracy": []}
    print(f"{os.cpu_count()} CPUs, {_load()}, torch {torch.__version__}", flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        jpeg, tactile, frames = sim_frame(Path(tmp))
        ckpt = args.checkpoint or paper_checkpoint(Path(tmp), frames)
        budget = args.samples * PERIOD_S * 3

        def measure(key: str, call: Callable[[], object], floor: dict | None) -> dict:
            s = stats(paced_ms(call, args.samples, budget_s=budget))
            report["runs"][key] = s
            print(_row(key, s, floor), flush=True)
            return s

        floors: dict[tuple[str, int], dict] = {}
        conditions = [c for c in ("quiet", "load") if c not in args.skip]
        for condition in conditions:
            print(f"\n{condition}: {_load()}", flush=True)
            for threads in args.threads:
                sched = "none"
                with busy_load(sched) if condition == "load" else _nothing():
                    floor = measure(f"{condition} t{threads} floor", floor_call(threads), None)
                    floors[(condition, threads)] = floor
                    chosen = names if condition == "quiet" else (args.load_runtimes or names)
                    for name in chosen:
                        call, built = estimator_call(ckpt, name, threads, jpeg, tactile)
                        s = measure(f"{condition} t{threads} {name}", call, floor)
                        s["build_s"] = built
                print(f"  ({_load()})", flush=True)
        if "load" in conditions and args.schedule_runtime:
            print(f"\nload, scheduling variants, runtime {args.schedule_runtime}: {_load()}")
            for threads in args.threads:
                for sched in args.schedules:
                    priority = "fifo" if sched == "priority-fifo" else "normal"
                    call, _ = estimator_call(
                        ckpt, args.schedule_runtime, threads, jpeg, tactile, priority
                    )
                    with busy_load(sched):
                        measure(
                            f"load t{threads} {args.schedule_runtime} {sched}",
                            call,
                            floors.get(("load", threads)),
                        )
            print(f"  ({_load()})", flush=True)
        if "accuracy" not in args.skip:
            for ck, ds in args.accuracy:
                print(f"\naccuracy: {ck} on {ds} ({_load()})", flush=True)
                torch.set_num_threads(min(args.threads))
                report["accuracy"].append(
                    accuracy(
                        Path(ck), Path(ds), names, frames=args.frames, calib=16, trials=args.trials
                    )
                )
    report["load_average_end"] = os.getloadavg()
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=2) + "\n")


@contextmanager
def _nothing() -> Iterator[None]:
    yield


if __name__ == "__main__":
    main()
