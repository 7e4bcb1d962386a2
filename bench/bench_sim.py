"""Speed of the simulated rig: CPU time per simulated second, against real time.

    .venv/bin/python bench/bench_sim.py [--seconds 10] [--repeats 3] [--calls N]

One simulated second of a trial publishes 30 rendered, JPEG-encoded 640x480 frames, 10 tactile
frames, 10 ground-truth and 10 gripper samples, after 600 physics steps. The target is at least
20x faster than real time on one core, so OpenCV runs single-threaded here and the cost is
process CPU time (what one core spends; other load on the machine does not count). Measured on
the hold of a static trial and on a fill (the pump's stream drawn too), each the median of
``--repeats`` runs. Baseline measured in the same run: JPEG-encoding the same frames alone
(the floor no renderer can go under), so ``vs encode`` says how much the simulation adds.

Camera-free fills (``SimRig(camera=False)``, ``vt-record --no-camera``), in the same run: the
fill phase of the rig alone with and without the camera (same seeds), and whole open-loop fill
trials recorded through ``record_trial`` (protocol, writer thread, fsync) with and without it,
as CPU time of the process (all threads) and wall time per simulated second; the ratios are
the camera-free speed-up.

``--calls N`` instead splits the rendering of ``N`` fill frames, rendered three times by rigs
of the same seed: as they are; with every OpenCV call recorded, then replayed alone on a copy
of its own arguments (OpenCV's pixel work); and with the drawing calls doing nothing (the
Python and numpy code around them). What is left is what the calls cost in place beyond their
time alone.
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the grasp-and-lift helper lives with the tests (tests.support)

from recorder.session import record_trial  # noqa: E402
from rigs.rig import TrialSpec  # noqa: E402
from rigs.sim import SimRig  # noqa: E402
from tests.support.sim import grasp_and_lift  # noqa: E402

TARGET_RATIO = 20.0


def _cpu(fn: Callable[[], object], n: int) -> float:
    """CPU seconds per call of ``fn``."""
    t0 = time.process_time()
    for _ in range(n):
        fn()
    return (time.process_time() - t0) / n


def _ready_trial(rig: SimRig, seed: int, *, fill: bool) -> None:
    """The cup grasped and lifted (and, for a fill, the pump running for 0.5 s)."""
    scenario = "fill" if fill else "static"
    grasp_and_lift(rig, TrialSpec(trial_id="bench", scenario=scenario, volume_ml=60.0, seed=seed))
    if fill:
        rig.pump.set(on=True, flow_ml_s=5.0)
        rig.wait(0.5)


class _Timed:
    """Accumulates the CPU time spent in one method of an object during a run."""

    def __init__(self, obj: object, name: str) -> None:
        self.cpu_s = 0.0
        inner = getattr(obj, name)

        def timed(*args: object) -> object:
            t0 = time.process_time()
            try:
                return inner(*args)
            finally:
                self.cpu_s += time.process_time() - t0

        setattr(obj, name, timed)


def _run(seed: int, seconds: float, *, fill: bool, camera: bool = True) -> dict[str, float]:
    """CPU and wall seconds per simulated second, and the shares of rendering and encoding."""
    rig = SimRig(camera=camera)
    rig.subscribe(lambda *_msg: None)
    _ready_trial(rig, seed, fill=fill)
    renderer = rig.renderer
    render = _Timed(renderer, "render") if renderer is not None else None
    encode = _Timed(renderer, "encode") if renderer is not None else None
    c0, w0 = time.process_time(), time.perf_counter()
    rig.wait(seconds)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    rig.end_trial()
    return {
        "cpu": cpu / seconds,
        "wall": wall / seconds,
        "render": render.cpu_s / seconds if render is not None else 0.0,
        "encode": encode.cpu_s / seconds if encode is not None else 0.0,
    }


def _recorded_fill(seed: int, folder: Path, *, camera: bool, target_ml: float) -> dict[str, float]:
    """A whole open-loop fill trial (protocol, writer thread, fsync): CPU and wall seconds per
    simulated second."""
    rig = SimRig(camera=camera)
    rig.connect()
    spec = TrialSpec(
        trial_id="bench-fill",
        scenario="fill",
        volume_ml=0.0,
        target_ml=target_ml,
        flow_ml_s=5.0,
        hold_s=1.0,
        seed=seed,
    )
    path = folder / f"fill_{seed}_{'cam' if camera else 'nocam'}.mcap"
    c0, w0 = time.process_time(), time.perf_counter()
    result = record_trial(rig, spec, path)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    assert result.status == "complete", result.message()
    sim_s = (result.outcome.end_time_ns - result.metadata.start_time_ns) / 1e9
    size = path.stat().st_size
    path.unlink()
    return {"cpu": cpu / sim_s, "wall": wall / sim_s, "sim_s": sim_s, "mib": size / 2**20}


_DRAWING = (
    "add",
    "addWeighted",
    "blur",
    "fillConvexPoly",
    "fillPoly",
    "GaussianBlur",
    "polylines",
    "scaleAdd",
)
"""The OpenCV calls that write pixels while a frame is rendered (what ``--calls`` skips)."""


def _skip_drawing(name: str) -> Callable[..., object]:
    """A stand-in for a drawing call that writes nothing; the blur returns its input (the
    renderer uses the blurred window it returns)."""
    if name == "GaussianBlur":
        return lambda src, *_args, **_kwargs: src
    return lambda *_args, **_kwargs: None


def _opencv_calls(seed: int, frames: int) -> None:
    """Every OpenCV call of ``frames`` fill frames, replayed alone, against rendering in place
    and against rendering with the drawing calls doing nothing; three rigs of the same seed,
    whose worlds are the same (the camera's draws do not depend on the pixels)."""
    originals = {
        name: fn
        for name in dir(cv2)
        if type(fn := getattr(cv2, name)).__name__ == "builtin_function_or_method"
    }
    calls: list[tuple[str, tuple[object, ...], dict[str, object]]] = []

    def recording(name: str, fn: Callable[..., object]) -> Callable[..., object]:
        def call(*args: object, **kwargs: object) -> object:
            calls.append((name, copy.deepcopy(args), copy.deepcopy(kwargs)))
            return fn(*args, **kwargs)

        return call

    # the same frames three times: as they are, with every call recorded, and with the drawing
    # calls doing nothing (what the Python and numpy code around them costs on its own)
    skipped = {name: _skip_drawing(name) for name in _DRAWING}
    cpu: dict[str, float] = {}
    for mode in ("in place", "recorded", "no drawing"):
        rig = SimRig()
        rig.subscribe(lambda *_msg: None)
        _ready_trial(rig, seed, fill=True)
        rig.wait(0.5)
        renderer = rig.renderer
        assert renderer is not None
        render = _Timed(renderer, "render")
        first = renderer.frames
        if mode == "recorded":
            for name, fn in originals.items():
                setattr(cv2, name, recording(name, fn))
        elif mode == "no drawing":
            for name, fn in skipped.items():
                setattr(cv2, name, fn)
        try:
            rig.wait(frames / rig.config.camera.fps)
        finally:
            for name, fn in originals.items():
                setattr(cv2, name, fn)
        shown = max(renderer.frames - first, 1)
        cpu[mode] = render.cpu_s / shown
    alone: dict[str, float] = {}
    count: dict[str, int] = {}
    for name, args, kwargs in calls:
        fn = originals[name]
        best = float("inf")
        for _ in range(5):
            a, k = copy.deepcopy(args), copy.deepcopy(kwargs)
            t0 = time.perf_counter()
            for _ in range(20):
                fn(*a, **k)
            best = min(best, (time.perf_counter() - t0) / 20)
        alone[name] = alone.get(name, 0.0) + best
        count[name] = count.get(name, 0) + 1
    print(
        f"OpenCV calls of {shown} fill frames (seed {seed}), each replayed alone (best of 5 x 20)"
    )
    print(f"{'':16s} {'calls/frame':>12s} {'us/frame':>9s}")
    for name in sorted(alone, key=alone.__getitem__, reverse=True):
        print(f"{name:16s} {count[name] / shown:12.2f} {alone[name] / shown * 1e6:9.1f}")
    drawing = sum(v for k, v in alone.items() if k in _DRAWING) / shown
    in_place, glue = cpu["in place"], cpu["no drawing"]
    print(f"{'the rendering of one frame (CPU)':44s} {'us':>6s} {'share':>6s}")
    for label, value in (
        ("as it is", in_place),
        ("its drawing calls, each alone", drawing),
        ("the code around them (calls skipped)", glue),
        ("the calls in place beyond their time alone", in_place - drawing - glue),
    ):
        print(f"  {label:42s} {value * 1e6:6.0f} {value / in_place:6.2f}")


def _camera_free(args: argparse.Namespace) -> None:
    print()
    print("camera-free fills (same seeds, same run): x real time with / without the camera")
    print(f"{'':34s} {'camera':>8s} {'no camera':>10s} {'speed-up':>9s}")
    runs = {
        cam: [_run(100 + i, args.seconds, fill=True, camera=cam) for i in range(args.repeats)]
        for cam in (True, False)
    }
    for key, label in (
        ("cpu", "fill phase, rig alone, CPU"),
        ("wall", "fill phase, rig alone, wall"),
    ):
        with_cam = statistics.median(r[key] for r in runs[True])
        without = statistics.median(r[key] for r in runs[False])
        print(f"{label:34s} {1 / with_cam:8.1f} {1 / without:10.1f} {with_cam / without:8.1f}x")
    with tempfile.TemporaryDirectory(prefix="bench_sim_") as tmp:
        folder = Path(tmp)
        rec = {
            cam: [
                _recorded_fill(200 + i, folder, camera=cam, target_ml=60.0)
                for i in range(args.repeats)
            ]
            for cam in (True, False)
        }
    for key, label in (("cpu", "recorded fill trial, CPU"), ("wall", "recorded fill trial, wall")):
        with_cam = statistics.median(r[key] for r in rec[True])
        without = statistics.median(r[key] for r in rec[False])
        print(f"{label:34s} {1 / with_cam:8.1f} {1 / without:10.1f} {with_cam / without:8.1f}x")
    sim_s = statistics.median(r["sim_s"] for r in rec[True])
    mib = (
        statistics.median(r["mib"] for r in rec[True]),
        statistics.median(r["mib"] for r in rec[False]),
    )
    print(
        f"  (a fill to 60 ml at 5 ml/s: {sim_s:.1f} simulated s; log {mib[0]:.1f} MiB with the "
        f"camera, {mib[1]:.2f} MiB without)"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per run")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--no-camera-free", action="store_true", help="skip the camera-free comparison"
    )
    parser.add_argument(
        "--calls",
        type=int,
        metavar="N",
        help="only split the rendering of N fill frames into OpenCV's calls and the rest",
    )
    args = parser.parse_args()
    cv2.setNumThreads(1)
    if args.calls is not None:
        if args.calls < 1:
            parser.error("--calls needs at least 1 frame")
        _opencv_calls(100, args.calls)
        return 0

    rig = SimRig()
    t0 = time.process_time()
    _ready_trial(rig, 1, fill=False)
    setup_s = time.process_time() - t0
    world = rig.world
    assert world is not None
    per_step = _cpu(world.step, 3000)
    per_tactile = _cpu(lambda: rig._tactile_msg(0), 100)
    rig.end_trial()

    print(
        f"simulated rig, one core (cv2 threads = {cv2.getNumThreads()}), {args.repeats} runs x {args.seconds:g} simulated s, load average {os.getloadavg()[0]:.1f}"
    )
    print(
        f"{'':22s} {'CPU ms/sim s':>13s} {'x real time':>12s} {'best x':>7s} {'wall x':>7s} {'render ms':>10s} {'encode ms':>10s} {'other ms':>9s}"
    )
    ok = True
    for name, fill in (("static hold", False), ("fill (stream drawn)", True)):
        runs = [_run(100 + i, args.seconds, fill=fill) for i in range(args.repeats)]
        med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        best = min(r["cpu"] for r in runs)
        ratio = 1.0 / med["cpu"]
        ok &= ratio >= TARGET_RATIO
        other = med["cpu"] - med["render"] - med["encode"]
        print(
            f"{name:22s} {med['cpu'] * 1e3:13.1f} {ratio:12.1f} {1.0 / best:7.1f} {1.0 / med['wall']:7.1f}"
            f" {med['render'] * 1e3:10.1f} {med['encode'] * 1e3:10.1f} {other * 1e3:9.1f}"
        )
        floor = med["encode"]
        print(
            f"{'  baseline: encode only':22s} {floor * 1e3:13.1f} {1.0 / floor:12.1f}   (the same frames; simulation = {med['cpu'] / floor:.2f}x encode)"
        )
    qualities = sorted({int(_run_quality(100 + i)) for i in range(args.repeats)})
    print(f"JPEG qualities of the runs' trials: {qualities}")
    print(
        f"physics {rig.config.physics_rate_hz} steps x {per_step * 1e6:.1f} us = {rig.config.physics_rate_hz * per_step * 1e3:.1f} ms; "
        f"tactile {rig.config.skin.rate_hz:g} frames x {per_tactile * 1e3:.3f} ms = {rig.config.skin.rate_hz * per_tactile * 1e3:.1f} ms per simulated second"
    )
    print(f"trial setup (scene, noise field, skin) and its first 2 s: {setup_s * 1e3:.0f} ms CPU")
    print(
        f"target >= {TARGET_RATIO:g}x real time on one core (median): {'met' if ok else 'MISSED'}"
    )
    if not args.no_camera_free:
        _camera_free(args)
    print(f"load average at the end: {os.getloadavg()[0]:.1f}")
    return 0 if ok else 1


def _run_quality(seed: int) -> int:
    rig = SimRig()
    return int(
        rig.begin_trial(TrialSpec(trial_id="q", volume_ml=60.0, seed=seed))["camera_jpeg_quality"]
    )


if __name__ == "__main__":
    raise SystemExit(main())
