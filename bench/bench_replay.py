"""vt-replay's real-time factor against the batched-inference bound.

Measured in one run, on the machine it runs on, for a fused multi-task checkpoint with the paper
preset's settings (224 px, fp32, channels-last) and one with the ``cpu`` preset's (64 px, bf16
autocast, channels-last; :mod:`training.presets`), each on the estimator's runtime as
``vt-replay`` loads it with ``--runtime``: by default vt-replay's own default, ``auto`` (``int8``
for these checkpoints, which carry calibration images as trained ones do; ``--runtime preset``:
the one that computes as the preset says, ``fp32`` for the paper's, ``bf16`` for the cpu
preset's):

- the bound: the network's throughput at a batch of 32 (``training.inference.forward_batch`` on
  uint8 images of the input size, normalisation included; images/s) divided by the 10 Hz tactile
  rate: the log seconds per wall second a replay could reach if the network ran on every tactile
  step and nothing else cost time; measured before and after the replays, the mean is the bound
  (both are printed: the machine's load moves it);
- the same batch with the preprocessing (``predict_batch`` from the camera's JPEG frames: decode,
  fit, resize, crop, one frame after the other), the part of a step's cost that is not the
  network;
- vt-replay's real-time factor (log seconds per wall second, as the summary reports it) on a
  simulated fill, run through ``replay.cli.replay_main`` as the console script runs it: batched
  (the default, ``replay.replayer.BATCH_STEPS`` steps per call, and 32), with the Rerun recording (``--rerun``), and one step at a
  time (``--batch 1``, the closed loop's path), each run ``--replays`` times (default 3; the run
  of median wall time is reported: a replay of the cpu model takes a quarter of a second, which
  one run measures poorly); each as a ratio to the bound, and its estimates
  per second (the held steps over the replay's wall time) as a share of the network's images/s
  (1: the replay costs what the network costs, nothing else);
- reading and decoding the same log alone (the replay's floor without any estimate).

The estimator's single-step latency against the 100 ms tactile period (the closed loop's
concern) is ``bench/bench_inference.py``'s, per runtime, quiet and under load.

Only the steps while the cup is held are estimated (the estimator does not run during the
approach and the lift), so a replay can pass the bound; the bound is what a log estimated at
every step would reach. The weights are freshly initialised (speed does not depend on their
values), the frames are cut to the log's camera region as a model trained on ``vt-label``'s
default dataset has them, and the checkpoints carry 32 of the log's frames as calibration images
(a trained one carries 32 of its training frames); they go through ``save_checkpoint`` /
``Estimator.load`` like trained ones.
Each model's network is measured on every torch thread count of ``--threads`` (default 1 and 2)
at batch 32 and the faster gives the bound (on a loaded machine one thread can be several
times faster than two); the batched replay runs on every count too (it prepares the frames on
its threads as well, so the network's faster count need not be the replay's), and its faster
count runs the other replays. Run: ``.venv/bin/python bench/bench_replay.py`` (a few minutes on 2 idle cores;
``--threads``, ``--runtime``, ``--json``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import torch

from recorder.batch import run_batch
from recorder.config import RecordConfig
from replay.cli import replay_main
from replay.estimator import Estimator
from replay.pipeline import HELD_PHASES
from replay.player import play
from replay.replayer import BATCH_STEPS
from schemas import topics as T
from schemas.log import open_log
from training.calibration import N_CALIBRATION
from training.checkpoint import ModelInfo, save_checkpoint
from training.inference import forward_batch, model_image, predict_batch
from training.presets import Preset, cpu, paper
from training.runtimes import fresh_model

TACTILE_HZ = 10.0
BATCH = 32
PRESET_RUNTIME = "preset"
"""``--runtime preset``: the runtime that computes as the preset says (``bf16`` for bf16 autocast,
else ``fp32``)."""


@dataclass(frozen=True, slots=True)
class Model:
    name: str
    preset: Preset
    runtime: str

    @property
    def what(self) -> str:
        p = self.preset
        return (
            f"{p.input_size} px, {'bf16 autocast' if p.bf16_cpu else 'fp32'}"
            f"{', channels-last' if p.channels_last else ''}; runtime {self.runtime}"
        )


def make_checkpoint(
    folder: Path, preset: Preset, frames: list[bytes], roi_px: list[int] | None = None
) -> Path:
    """A fused multi-task checkpoint with fresh weights (:func:`training.runtimes.fresh_model`)
    and ``preset``'s input size, autocast and layout, its frames cut to ``roi_px`` as a model
    trained on ``vt-label``'s default dataset (``--image-roi log``) has them, carrying
    :data:`N_CALIBRATION` of ``frames`` (camera frames, evenly spaced) as calibration images."""
    model, info = fresh_model(preset.input_size)
    info = replace(
        info,
        autocast_bf16=preset.bf16_cpu,
        channels_last=preset.channels_last,
        preset=preset.name,
        image_roi_px=roi_px,
    )
    path = folder / f"fused-{preset.name}-{preset.input_size}.ckpt"
    save_checkpoint(path, model, info, calibration=frames_calibration(frames, info))
    return path


def frames_calibration(frames: list[bytes], info: ModelInfo) -> torch.Tensor:
    """:data:`N_CALIBRATION` of a log's camera frames, evenly spaced, as the network sees them:
    a fresh checkpoint's calibration images (a trained one carries its training frames)."""
    picked = np.linspace(0, len(frames) - 1, N_CALIBRATION).round().astype(int)
    return torch.stack([model_image(frames[i], info) for i in picked])


def _median_s(call: Any, repeats: int) -> float:
    call()  # warm-up (first-call allocations, oneDNN primitive creation)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def network_rate(est: Estimator, *, repeats: int) -> float:
    """Images/s of the network alone at a batch of :data:`BATCH` (uint8 images of the input
    size; the normalisation and the forward pass on the estimator's runtime)."""
    side = est.info.input_size
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (BATCH, 3, side, side), dtype=torch.uint8, generator=g)
    tactile = torch.zeros(BATCH, 27)
    est.model.eval()

    def call() -> None:
        forward_batch(est.model, est.info, images, tactile, runner=est.runner)

    return BATCH / _median_s(call, repeats)


def pipeline_rate(est: Estimator, jpegs: list[bytes], *, repeats: int) -> float:
    """Images/s at a batch of :data:`BATCH` from the camera's JPEG frames (``predict_batch``:
    decode, fit, resize, crop, then the network)."""
    frames = (jpegs * BATCH)[:BATCH]
    tactile = np.zeros((BATCH, 27), np.float32)

    def call() -> None:
        predict_batch(est.model, est.info, frames, tactile, runner=est.runner)

    return BATCH / _median_s(call, repeats)


def replay_rtf(log: Path, ckpt: Path, out: Path, *extra: str, times: int = 1) -> dict[str, Any]:
    """vt-replay's summary (real-time factor, wall time, steps) for one run of the CLI; with
    ``times`` > 1, the run of median wall time among that many (``all_realtime_factors``: each
    run's, in order)."""
    runs = []
    for _ in range(times):
        summary = out.with_suffix(".json")
        argv = [str(log), "--model", str(ckpt), "--json", str(summary), "-q", *extra]
        devnull = open(os.devnull, "w")  # noqa: SIM115 (the summary's lines are not the report)
        stdout, sys.stdout = sys.stdout, devnull
        try:
            code = replay_main(argv)
        finally:
            sys.stdout = stdout
            devnull.close()
        if code != 0:
            raise SystemExit(f"vt-replay {' '.join(argv)} exited {code}")
        runs.append(json.loads(summary.read_text()))
        summary.unlink()
        if "--rerun" in extra:  # vt-replay refuses to overwrite a recording
            Path(extra[extra.index("--rerun") + 1]).unlink()
    data = sorted(runs, key=lambda r: r["wall_s"])[len(runs) // 2]
    data["all_realtime_factors"] = [r["realtime_factor"] for r in runs]
    return data


def read_only_s(path: Path) -> float:
    t0 = time.perf_counter()
    log = open_log(path)
    for _ in log.messages():
        pass
    return time.perf_counter() - t0


def held_steps(path: Path) -> int:
    """The log's tactile steps while the cup is held: the ones the estimator runs at."""
    return sum(s is not None and s.phase in HELD_PHASES for _, s in play(open_log(path)))


def _load() -> str:
    return "load average " + ", ".join(f"{v:.1f}" for v in os.getloadavg())


def record_fill(root: Path, *, fill_to_ml: float) -> Path:
    run_batch(
        RecordConfig(
            out=root / "raw", rig="sim", trials=1, seed=3, fill_to_ml=fill_to_ml, flow_ml_s=10,
            hold_s=1.0, quiet=True,
        )
    )  # fmt: skip
    return root / "raw" / "trial_0000.mcap"


def bench_model(
    model: Model, root: Path, log_path: Path, jpegs: list[bytes], args: argparse.Namespace
) -> dict[str, Any]:
    log = open_log(log_path)
    frames = [bytes(m.message.data) for m in log.messages([T.CAMERA])]
    ckpt = make_checkpoint(root, model.preset, frames, log.metadata.camera_roi_px)
    repeats = args.repeats
    by_threads = {}
    for n in args.threads:
        est = Estimator.load(ckpt, threads=n, runtime=model.runtime)
        by_threads[n] = network_rate(est, repeats=repeats)
    best = max(by_threads, key=lambda n: by_threads[n])  # the faster setting in this run
    est = Estimator.load(ckpt, threads=best, runtime=model.runtime)
    row: dict[str, Any] = {"model": model.name, "what": model.what, "runtime": est.runtime}
    row["network_img_s_by_threads"] = by_threads
    row["threads"] = best
    row["network_img_s_before"] = by_threads[best]
    row["pipeline_img_s"] = pipeline_rate(est, jpegs, repeats=repeats)
    row["load_before"] = os.getloadavg()
    # the replay prepares its frames on its torch threads too, so the thread count that runs
    # the network fastest need not run the replay fastest: the batched replay on each count,
    # and the faster of them runs the other variants
    batched = {
        n: replay_rtf(
            log_path, ckpt, root / f"r1-{n}", "--threads", str(n), "--runtime", model.runtime,
            times=args.replays,
        )
        for n in args.threads
    }  # fmt: skip
    replay_threads = max(batched, key=lambda n: batched[n]["realtime_factor"])
    row["replay_threads"] = replay_threads
    row["batched_realtime_factor_by_threads"] = {
        n: r["realtime_factor"] for n, r in batched.items()
    }
    common = ("--threads", str(replay_threads), "--runtime", model.runtime)
    runs = {
        "batched": batched[replay_threads],
        "batched_32": replay_rtf(
            log_path, ckpt, root / "r4", *common, "--batch", "32", times=args.replays
        ),
        "batched_rrd": replay_rtf(
            log_path, ckpt, root / "r2", *common, "--rerun", str(root / f"{model.name}.rrd"),
            times=args.replays,
        ),
    }  # fmt: skip
    if not args.no_single:
        runs["one_by_one"] = replay_rtf(
            log_path, ckpt, root / "r3", *common, "--batch", "1", times=args.replays
        )
    row["load_after"] = os.getloadavg()
    torch.set_num_threads(best)  # each replay set its own
    row["network_img_s_after"] = network_rate(est, repeats=repeats)
    img_s = (row["network_img_s_before"] + row["network_img_s_after"]) / 2
    row["bound_x"] = img_s / TACTILE_HZ
    row["estimated_steps"] = held = held_steps(log_path)
    for key, s in runs.items():
        row[key] = {
            "realtime_factor": s["realtime_factor"],
            "all_realtime_factors": s["all_realtime_factors"],
            "wall_s": s["wall_s"],
            "steps": s["steps"],
            "batch": s["batch"],
            "of_bound": s["realtime_factor"] / row["bound_x"],
            "estimates_per_s": held / s["wall_s"],
            "of_network_rate": held / s["wall_s"] / img_s,
        }
    return row


def _print_row(row: dict[str, Any], span_s: float) -> None:
    before, after = row["network_img_s_before"], row["network_img_s_after"]
    tried = ", ".join(f"{v:.1f} on {n}" for n, v in row["network_img_s_by_threads"].items())
    replays = ", ".join(
        f"{v:.1f}x on {n}" for n, v in row["batched_realtime_factor_by_threads"].items()
    )
    print(
        f"\n{row['model']} ({row['what']}):\n"
        f"  network at batch {BATCH}, img/s by torch threads: {tried}; {row['threads']} used\n"
        f"  vt-replay (batches of {BATCH_STEPS}) by torch threads: {replays}; "
        f"{row['replay_threads']} used for the replays\n"
        f"  network at batch {BATCH}: {before:.1f} img/s before the replays, {after:.1f} after "
        f"-> bound {row['bound_x']:.1f}x real time ({row['estimated_steps']} of the log's steps "
        f"held: estimated); with the preprocessing from JPEG "
        f"{row['pipeline_img_s']:.1f} img/s ({_load()})"
    )
    for key, label in (
        ("batched", f"vt-replay (batches of {BATCH_STEPS})"),
        ("batched_32", "vt-replay --batch 32 (the earlier default)"),
        ("batched_rrd", "vt-replay with --rerun .rrd"),
        ("one_by_one", "vt-replay --batch 1 (one step at a time)"),
    ):
        if key in row:
            r = row[key]
            print(
                f"  {label}: {r['realtime_factor']:.1f}x real time ({r['wall_s']:.2f} s for "
                f"{span_s:.1f} s of log) = {r['of_bound']:.2f} of the bound; "
                f"{r['estimates_per_s']:.1f} estimates/s = {r['of_network_rate']:.2f} of the "
                "network's rate"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--threads",
        type=int,
        nargs="+",
        default=[1, 2],
        help="torch thread counts to try; the faster at batch 32 runs the rest (default 1 2)",
    )
    parser.add_argument(
        "--runtime",
        default="auto",
        help="the estimator's runtime, vt-replay's --runtime (default auto, vt-replay's; "
        "'preset': the preset's arithmetic, fp32 or bf16)",
    )
    parser.add_argument("--fill-to", type=float, default=80.0, help="simulated fill, ml")
    parser.add_argument("--repeats", type=int, default=3, help="batches per throughput")
    parser.add_argument("--models", nargs="+", default=["paper", "cpu"], choices=("paper", "cpu"))
    parser.add_argument(
        "--replays", type=int, default=3, help="runs of each replay (the median is reported)"
    )
    parser.add_argument("--no-single", action="store_true", help="skip vt-replay --batch 1")
    parser.add_argument("--json", type=Path, help="write the measurements here")
    args = parser.parse_args()
    print(f"{os.cpu_count()} CPUs, torch {torch.__version__}, {_load()}")
    presets = {"paper": paper(), "cpu": cpu()}
    report: dict[str, Any] = {"cpus": os.cpu_count(), "threads": args.threads, "rows": []}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        log_path = record_fill(root, fill_to_ml=args.fill_to)
        log = open_log(log_path)
        jpegs = [bytes(m.message.data) for m in log.messages([T.CAMERA])][-BATCH:]
        span_s = (log.end_time_ns - log.start_time_ns) / 1e9
        read_s = read_only_s(log_path)
        counts = log.counts()
        print(
            f"simulated fill to {args.fill_to:g} ml: {span_s:.1f} s of log, "
            f"{counts.get(T.TACTILE, 0)} tactile steps, {counts.get(T.CAMERA, 0)} camera frames; "
            f"reading and decoding it alone {read_s:.2f} s = {span_s / read_s:.0f}x real time"
        )
        report.update(log_span_s=span_s, read_only_s=read_s, tactile_steps=counts.get(T.TACTILE))
        for name in args.models:
            preset = presets[name]
            runtime = args.runtime
            if runtime == PRESET_RUNTIME:
                runtime = "bf16" if preset.bf16_cpu else "fp32"
            row = bench_model(Model(name, preset, runtime), root, log_path, jpegs, args)
            _print_row(row, span_s)
            report["rows"].append(row)
    report["load_end"] = os.getloadavg()
    print(f"\n{_load()}")
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
