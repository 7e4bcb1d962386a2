"""Skin faults on the hardware path: the emulated skin freezes (repeats one frame forever) or
falls silent (stops writing, the port still open), and the serial driver and the hardware rig
see them as they are: identical frames that keep coming, reads that time out."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Literal, cast

import numpy as np
import pytest
from google.protobuf.message import Message

from rigs.hardware import HardwareRig
from rigs.hardware.config import TactileConfig, load_rig_config
from rigs.hardware.emulators import PtyDevice, TactileEmulator
from rigs.hardware.emulators.serial_devices import default_frame
from rigs.hardware.tactile import SerialTactileSensor
from rigs.rig import TrialSpec
from schemas.errors import DeviceError
from schemas.messages import TactileFrame
from schemas.topics import TACTILE
from tests.support.hardware import EmulatedBench

RATE_HZ = 50.0


@pytest.fixture
def pty() -> Iterator[PtyDevice]:
    device = PtyDevice()
    yield device
    device.close()


@pytest.fixture
def sensor(pty: PtyDevice, request: pytest.FixtureRequest) -> Iterator[SerialTactileSensor]:
    fmt = cast(Literal["ascii", "binary"], getattr(request, "param", "binary"))
    sensor = SerialTactileSensor(TactileConfig(port=pty.path, format=fmt, rate_hz=RATE_HZ))
    sensor.connect()
    yield sensor
    sensor.close()


def _read(
    sensor: SerialTactileSensor, count: int, timeout_s: float = 5.0
) -> tuple[list[tuple[int, tuple[float, ...]]], list[tuple[float, int]]]:
    """Frames until ``count`` (or the timeout), and every call's (duration s, frames got)."""
    frames: list[tuple[int, tuple[float, ...]]] = []
    calls: list[tuple[float, int]] = []
    deadline = time.monotonic() + timeout_s
    while len(frames) < count and time.monotonic() < deadline:
        began = time.monotonic()
        got = sensor.read_frames()
        calls.append((time.monotonic() - began, len(got)))
        frames += got
    return frames, calls


@pytest.mark.parametrize("sensor", ["ascii", "binary"], indirect=True)
def test_a_frozen_skin_reaches_the_driver_as_one_frame_repeated(
    pty: PtyDevice, sensor: SerialTactileSensor
) -> None:
    fmt = sensor.config.format
    emu = TactileEmulator(pty, fmt=fmt, rate_hz=RATE_HZ, freeze_after=5).start()
    try:
        frames, _calls = _read(sensor, 15)
    finally:
        emu.stop()
    assert len(frames) == 15
    values = [v for _t, v in frames]
    frozen = values[-1]
    np.testing.assert_allclose(frozen, default_frame(4), atol=1e-3)  # ascii: 3 decimals
    first = values.index(frozen)
    assert all(v == frozen for v in values[first:])  # the same 27 values, bit for bit
    assert len(values) - first >= 10
    # before it, the live frames (an ascii stream's first line is dropped: it may be partial)
    assert 3 <= first <= 4 and len(set(values[:first])) == first
    times = [t for t, _v in frames]
    assert times == sorted(times) and times[-1] > times[first]  # fresh receive times
    assert sensor.bad_frames == 0  # well-formed frames: nothing for the parser to see


def test_a_silent_skin_makes_the_drivers_reads_time_out_then_frames_resume(
    pty: PtyDevice, sensor: SerialTactileSensor
) -> None:
    emu = TactileEmulator(
        pty, fmt="binary", rate_hz=RATE_HZ, silent_after=5, silent_frames=25
    ).start()
    try:
        frames, calls = _read(sensor, 10)
    finally:
        emu.stop()
    assert len(frames) == 10
    values = [v for _t, v in frames]
    # the frames of slots 0-4, nothing for 25 slots (0.5 s), then the slots from 30 on
    want = [default_frame(i) for i in (*range(5), *range(30, 35))]
    np.testing.assert_array_equal(np.array(values, np.float32), np.array(want, np.float32))
    times = [t for t, _v in frames]
    gap_s = (times[5] - times[4]) / 1e9
    assert 0.4 < gap_s < 1.5
    empty = [duration for duration, got in calls if got == 0]
    # the silence: reads that return nothing after their 50 ms timeout, no error, no bad frame
    assert len(empty) >= 5 and max(empty) < 0.5
    assert sensor.bad_frames == 0


def test_the_hardware_rig_passes_a_frozen_skin_on_and_stops_at_a_silent_one(
    emulated_bench: EmulatedBench,
) -> None:
    skin = emulated_bench.skin
    rig = HardwareRig(load_rig_config(emulated_bench.config))
    frames: list[TactileFrame] = []

    def sink(topic: str, _log_ns: int, _pub_ns: int, msg: Message) -> None:
        if topic == TACTILE:
            assert isinstance(msg, TactileFrame)
            frames.append(msg)

    rig.subscribe(sink)
    with rig:
        rig.begin_trial(TrialSpec(trial_id="t1"))
        rig.wait(0.2)
        skin.freeze_after = skin.slots
        rig.wait(0.6)  # longer than [tactile] timeout_s (0.5 s): a frozen skin is no silence
        frozen_from = len(frames)
        rig.wait(0.4)
        assert rig.fault is None
        tail = frames[frozen_from:]
        assert len(tail) >= 4
        assert all(list(f.flux_ut) == list(tail[0].flux_ut) for f in tail)
        seqs = [f.sequence for f in tail]
        stamps = [f.capture_time_ns for f in tail]
        assert seqs == sorted(set(seqs)) and stamps == sorted(set(stamps))

        skin.silent_after = skin.slots  # from now on, for good; the port stays open
        started = time.monotonic()
        with pytest.raises(DeviceError, match=r"tactile skin on .*: no sample for 0.[5-9] s"):
            rig.wait(3.0)
        assert time.monotonic() - started < 2.0
        rig.end_trial()
