"""Recorder benchmark: throughput, CPU cost at the nominal rate, write path vs a bare writer.

Nominal rate: 30 Hz 640x480 JPEG camera, 10 Hz tactile (27 values), 10 Hz gripper state,
10 Hz ground truth: 60 messages/s, ~1.5 MB/s with drawn scenes of ~48 KiB per frame.

1. Write path. A replay rig publishes pre-encoded nominal-rate samples (log times 1/30 s
   apart) as fast as the recorder takes them, through the whole recording path: rig.publish ->
   sink -> bounded queue -> writer thread -> TrialWriter (0.25 s chunks, fsync). Reported as
   seconds of nominal data written per wall second ("x nominal"; target >= 10) and against a
   bare mcap Writer (one thread, no queue, no fsync, same payloads) in the same run.
2. CPU at nominal rate. Process CPU time per second of recorded data, for the replay rig
   (the recorder alone: its sources cost nothing) and for the simulated rig, with recording
   minus without (target < 10% of one core beyond the simulator's own cost); the simulated rig
   is also run paced to the wall clock (``realtime=True``) for a direct measurement.
3. Sustained throughput with the simulated devices: the simulated rig unpaced, recording,
   in simulated seconds per wall second.

Run: ``.venv/bin/python bench/bench_record.py [--quick]``; results go to docs/benchmarks.md
("Recorder") by hand.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from google.protobuf.message import Message
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType, IndexType, Writer
from mcap_protobuf.schema import register_schema

from recorder.protocol import ProtocolResult
from recorder.session import RecordingConfig, record_trial
from rigs.rig import Rig, TrialSpec
from schemas import topics as T
from schemas.messages import (
    MESSAGE_TYPES,
    CompressedImage,
    GripperState,
    TactileFrame,
    VolumeSample,
)

EPOCH_NS = 1_767_225_600_000_000_000
NOMINAL_MSGS_PER_S = 60


def _scene(i: int, rng: np.random.Generator) -> np.ndarray:
    """A drawn 640x480 scene (table, cup, liquid, noise) that encodes to ~48 KiB at q90."""
    img = np.empty((480, 640, 3), np.uint8)
    img[:] = (170, 180, 190)
    img[300:] = (120, 100, 80)
    cv2.rectangle(img, (250, 120), (390, 330), (230, 230, 225), -1)
    level = 320 - (i % 150)
    cv2.rectangle(img, (255, level), (385, 325), (200, 120, 60), -1)
    cv2.circle(img, (320 + (i % 40), 90), 30, (60, 60, 200), -1)
    noise = rng.normal(0, 4.5, img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def _frames(n: int) -> list[bytes]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        ok, buf = cv2.imencode(".jpg", _scene(i, rng), [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        out.append(buf.tobytes())
    return out


def _nominal_stream(seconds: float, frames: list[bytes]) -> list[tuple[str, int, Message]]:
    """(topic, log_time_ns, message) at the nominal rates, in log-time order."""
    items: list[tuple[str, int, Message]] = []
    n_cam = round(seconds * 30)
    for i in range(n_cam):
        t = EPOCH_NS + i * 1_000_000_000 // 30
        img = CompressedImage(frame_id="camera", format="jpeg", data=frames[i % len(frames)])
        img.timestamp.FromNanoseconds(t)
        items.append((T.CAMERA, t, img))
        if i % 3 == 0:
            k = i // 3
            flux = [float(10 * c + 0.01 * k) for c in range(27)]
            items.append(
                (T.TACTILE, t + 1000, TactileFrame(capture_time_ns=t, sequence=k, flux_ut=flux))
            )
            items.append((T.GRIPPER_STATE, t + 2000, GripperState(capture_time_ns=t, force_n=20.0)))
            items.append(
                (
                    T.GROUND_TRUTH,
                    t + 3000,
                    VolumeSample(sample_time_ns=t, volume_ml=50.0, source=VolumeSample.SIMULATOR),
                )
            )
    return items


class _Clock:
    def __init__(self) -> None:
        self.t = EPOCH_NS

    def now_ns(self) -> int:
        return self.t


class ReplayRig(Rig):
    """Publishes a pre-built sample list as fast as the sinks take it (sources cost ~nothing)."""

    kind = "sim"

    def __init__(self, items: list[tuple[str, int, Message]]) -> None:
        super().__init__()
        self._clock = _Clock()
        self.clock = self._clock
        self._items = items
        self._next = 0

    def connect(self) -> None:
        pass

    def disconnect(self) -> None:
        pass

    def begin_trial(self, spec: TrialSpec) -> dict[str, Any]:
        self._clock.t = EPOCH_NS
        self._next = 0
        return {"container": "bench", "premeasured_volume_ml": 50.0, "rig_name": "replay"}

    def end_trial(self) -> dict[str, Any]:
        return {}

    def wait(self, seconds: float) -> None:
        end = self._clock.t + round(seconds * 1e9)
        items = self._items
        while self._next < len(items) and items[self._next][1] <= end:
            topic, t, msg = items[self._next]
            self._clock.t = t
            self.publish(topic, t, t, msg)
            self._next += 1
        self._clock.t = end

    def wait_for(self, topic: str, timeout_s: float = 1.0) -> tuple[int, Message] | None:
        self.wait(timeout_s)
        return None


def _wait_protocol(seconds: float) -> Any:
    """A trial protocol that only lets the rig run for ``seconds`` (its clock's seconds), so
    that what is timed is the recording of the samples, not a grasp."""

    def protocol(rig: Rig, spec: TrialSpec, **_: Any) -> ProtocolResult:
        rig.wait(seconds)
        return ProtocolResult()

    return protocol


def bench_write_path(
    items: list[tuple[str, int, Message]], seconds: float, folder: Path, *, fsync: bool = True
) -> dict[str, float]:
    rig = ReplayRig(items)
    path = folder / f"replay_{time.monotonic_ns()}.mcap"
    cpu0, wall0 = time.process_time(), time.perf_counter()
    result = record_trial(
        rig,
        TrialSpec(trial_id="bench"),
        path,
        config=RecordingConfig(fsync=fsync),
        protocol=_wait_protocol(seconds),
    )
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    assert result.status == "complete", result.message()
    n = sum(result.outcome.counts.values())
    assert n == len(items), (n, len(items))
    size = path.stat().st_size
    path.unlink()
    return {"wall_s": wall, "cpu_s": cpu, "msgs": n, "bytes": size}


def bench_bare(items: list[tuple[str, int, Message]], folder: Path) -> dict[str, float]:
    path = folder / f"bare_{time.monotonic_ns()}.mcap"
    wall0 = time.perf_counter()
    with open(path, "wb", buffering=1024 * 1024) as f:
        w = Writer(f, compression=CompressionType.NONE, index_types=IndexType.ALL)
        w.start(profile=T.PROFILE, library="bench")
        channels = {}
        for topic, registered in T.TOPICS.items():
            sid = register_schema(w, MESSAGE_TYPES[registered.schema])
            channels[topic] = w.register_channel(
                topic=topic, message_encoding=MessageEncoding.Protobuf, schema_id=sid
            )
        for topic, t, msg in items:
            w.add_message(
                channel_id=channels[topic], log_time=t, data=msg.SerializeToString(), publish_time=t
            )
        w.finish()
    wall = time.perf_counter() - wall0
    size = path.stat().st_size
    path.unlink()
    return {"wall_s": wall, "msgs": len(items), "bytes": size}


def _median(runs: list[dict[str, float]], key: str) -> float:
    return statistics.median(r[key] for r in runs)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter runs (a smoke test)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    seconds = 10.0 if args.quick else 60.0
    repeats = 1 if args.quick else args.repeats

    frames = _frames(90)
    mean_kib = sum(map(len, frames)) / len(frames) / 1024
    items = _nominal_stream(seconds, frames)
    print(f"nominal stream: {seconds:g} s, {len(items)} messages, JPEG mean {mean_kib:.1f} KiB")

    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_DIR")) as tmp:
        folder = Path(tmp)
        bench_write_path(items[: len(items) // 10], seconds / 10, folder)  # warm-up
        rec = [bench_write_path(items, seconds, folder) for _ in range(repeats)]
        nosync = [bench_write_path(items, seconds, folder, fsync=False) for _ in range(repeats)]
        bare = [bench_bare(items, folder) for _ in range(repeats)]

    rec_wall = _median(rec, "wall_s")
    bare_wall = _median(bare, "wall_s")
    rec_cpu = _median(rec, "cpu_s")
    x_nominal = seconds / rec_wall
    print("\n== 1. write path (replay rig -> sink -> queue -> writer thread -> TrialWriter, fsync)")
    print(
        f"recorder : {len(items) / rec_wall:8.0f} msg/s  {rec[0]['bytes'] / rec_wall / 1e6:6.1f} MB/s"
        f"  = {x_nominal:6.1f} x nominal   (target >= 10x: {'PASS' if x_nominal >= 10 else 'FAIL'})"
    )
    print(
        f"bare mcap: {len(items) / bare_wall:8.0f} msg/s  {bare[0]['bytes'] / bare_wall / 1e6:6.1f} MB/s"
        f"  = {seconds / bare_wall:6.1f} x nominal"
    )
    nosync_wall = _median(nosync, "wall_s")
    print(
        f"recorder without fsync: {len(items) / nosync_wall:8.0f} msg/s"
        f"  = {seconds / nosync_wall:6.1f} x nominal (the pipeline; the rest is fsync)"
    )
    print(
        f"throughput ratios: recorder / bare {bare_wall / rec_wall:.2f}, "
        f"recorder without fsync / bare {bare_wall / nosync_wall:.2f}"
    )
    print("\n== 2. CPU at nominal rate, replay rig (the recorder's own cost)")
    per_nominal_s = rec_cpu / seconds
    print(
        f"recorder CPU per second of nominal data: {per_nominal_s * 1e3:.1f} ms "
        f"= {100 * per_nominal_s:.2f}% of one core   (target < 10%: "
        f"{'PASS' if per_nominal_s < 0.10 else 'FAIL'})"
    )
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_DIR")) as tmp:
        _bench_sim(quick=args.quick, folder=Path(tmp), repeats=repeats)
    return 0


def _sim_run(seconds: float, folder: Path | None, *, realtime: bool = False) -> dict[str, float]:
    """One static trial of ``seconds`` on the simulated rig; recorded into ``folder`` or (None)
    the simulator alone, its samples published to no one."""
    from rigs.sim import SimRig

    rig = SimRig(realtime=realtime)
    rig.connect()
    spec = TrialSpec(trial_id="bench", seed=1, volume_ml=60.0)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    if folder is None:
        rig.begin_trial(spec)
        rig.wait(seconds)
        rig.end_trial()
    else:
        path = folder / f"sim_{time.monotonic_ns()}.mcap"
        result = record_trial(rig, spec, path, protocol=_wait_protocol(seconds))
        assert result.status == "complete", result.message()
        path.unlink()
    out = {"cpu_s": time.process_time() - cpu0, "wall_s": time.perf_counter() - wall0}
    rig.disconnect()
    return out


def _bench_sim(*, quick: bool, folder: Path, repeats: int) -> None:
    """Sections 2b, 2c and 3: the simulated rig with and without recording."""
    try:
        import rigs.sim  # noqa: F401
    except ImportError:
        print("\n(simulated rig not available: sections 2b, 2c and 3 skipped)")
        return
    seconds = 10.0 if quick else 30.0
    _sim_run(1.0, folder)  # warm-up (imports, first renderer)
    alone = [_sim_run(seconds, None) for _ in range(repeats)]
    rec = [_sim_run(seconds, folder) for _ in range(repeats)]
    cpu_alone, cpu_rec = _median(alone, "cpu_s"), _median(rec, "cpu_s")
    extra = (cpu_rec - cpu_alone) / seconds
    print("\n== 2b. CPU at nominal rate, simulated rig unpaced (per simulated second)")
    print(f"simulator alone : {1e3 * cpu_alone / seconds:6.1f} ms CPU per simulated second")
    print(f"with recording  : {1e3 * cpu_rec / seconds:6.1f} ms CPU per simulated second")
    print(
        f"recorder beyond the simulator: {100 * extra:.2f}% of one core at nominal rate "
        f"(target < 10%: {'PASS' if extra < 0.10 else 'FAIL'})"
    )
    if not quick:
        paced = 10.0
        alone_rt = _sim_run(paced, None, realtime=True)
        rec_rt = _sim_run(paced, folder, realtime=True)
        extra_rt = (rec_rt["cpu_s"] - alone_rt["cpu_s"]) / paced
        print("\n== 2c. CPU at nominal rate, simulated rig paced to the wall clock (realtime)")
        print(
            f"simulator alone {100 * alone_rt['cpu_s'] / alone_rt['wall_s']:.1f}% of one core, "
            f"with recording {100 * rec_rt['cpu_s'] / rec_rt['wall_s']:.1f}%: recorder "
            f"{100 * extra_rt:.2f}% (target < 10%: {'PASS' if extra_rt < 0.10 else 'FAIL'})"
        )
    wall_alone, wall_rec = _median(alone, "wall_s"), _median(rec, "wall_s")
    print("\n== 3. sustained throughput with the simulated devices (unpaced)")
    print(f"simulator alone : {seconds / wall_alone:6.1f} x nominal (simulated s per wall s)")
    print(
        f"with recording  : {seconds / wall_rec:6.1f} x nominal ({wall_alone / wall_rec:.2f} of alone)"
    )


if __name__ == "__main__":
    sys.exit(main())
