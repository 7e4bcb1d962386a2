"""The tactile skin: frame parsers, and the serial driver against an emulated skin on a pty."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rigs.hardware.config import TactileConfig
from rigs.hardware.emulators import PtyDevice, TactileEmulator
from rigs.hardware.emulators.serial_devices import default_frame
from rigs.hardware.tactile import SerialTactileSensor
from rigs.hardware.tactile_frames import (
    BINARY_FRAME_BYTES,
    SYNC,
    AsciiFrameParser,
    BinaryFrameParser,
    crc16_ccitt,
    encode_ascii_frame,
    encode_binary_frame,
)
from schemas.errors import DeviceError

FRAMES = [default_frame(i) for i in range(8)]


def _f32(values: tuple[float, ...]) -> np.ndarray:
    return np.asarray(values, dtype=np.float32)


def _bad_crc(frame: bytes) -> bytes:
    return frame[:-2] + bytes([frame[-2] ^ 0xFF, frame[-1]])


# -- formats --------------------------------------------------------------------------------------


def test_crc_is_ccitt_false_and_frame_is_112_bytes() -> None:
    assert crc16_ccitt(b"123456789") == 0x29B1
    frame = encode_binary_frame(FRAMES[0])
    assert len(frame) == BINARY_FRAME_BYTES == 112
    assert frame[:2] == SYNC == b"\xaa\x55"
    assert int.from_bytes(frame[-2:], "little") == crc16_ccitt(frame[2:-2])


@settings(max_examples=60, deadline=None)
@given(cuts=st.lists(st.integers(min_value=0, max_value=8 * 112), max_size=12))
def test_binary_parser_gives_the_same_frames_for_any_chunking(cuts: list[int]) -> None:
    stream = b"".join(encode_binary_frame(f) for f in FRAMES)
    parser = BinaryFrameParser()
    out: list[tuple[float, ...]] = []
    previous = 0
    for cut in [*sorted(cuts), len(stream)]:
        out += parser.feed(stream[previous:cut])
        previous = max(previous, cut)
    assert len(out) == len(FRAMES)
    np.testing.assert_array_equal(np.array(out, np.float32), np.array(FRAMES, np.float32))
    assert parser.bad_frames == 0


@settings(max_examples=60, deadline=None)
@given(garbage=st.lists(st.binary(min_size=1, max_size=300), min_size=7, max_size=7))
def test_binary_parser_recovers_every_frame_after_garbage(garbage: list[bytes]) -> None:
    # garbage without 0xAA cannot fake a sync marker; one loss of sync per garbage run
    runs = [g.replace(b"\xaa", b"\x00") for g in garbage]
    stream = encode_binary_frame(FRAMES[0])
    for run, frame in zip(runs, FRAMES[1:], strict=True):
        stream += run + encode_binary_frame(frame)
    parser = BinaryFrameParser()
    out = parser.feed(stream)
    np.testing.assert_array_equal(np.array(out, np.float32), np.array(FRAMES, np.float32))
    assert parser.bad_frames == len(runs)


def test_binary_parser_rejects_bad_crc_false_sync_and_non_finite_values() -> None:
    good = [encode_binary_frame(f) for f in FRAMES[:4]]
    nan_frame = encode_binary_frame((float("nan"),) * 27)
    stream = (
        good[0]
        + _bad_crc(encode_binary_frame(FRAMES[5]))  # damaged in transit
        + good[1]
        + b"\x01\xaa\x55\x02" * 3  # garbage holding false sync markers
        + good[2]
        + nan_frame
        + good[3]
    )
    parser = BinaryFrameParser()
    out = parser.feed(stream)
    assert [tuple(_f32(f)) for f in out] == [tuple(_f32(f)) for f in FRAMES[:4]]
    assert parser.bad_frames == 3


def test_binary_parser_skips_a_partial_first_frame_uncounted_then_a_truncated_one_counted() -> None:
    frames = [encode_binary_frame(f) for f in FRAMES[:3]]
    parser = BinaryFrameParser()
    out = parser.feed(frames[0][37:] + frames[1] + frames[2][:60] + frames[0])
    assert [tuple(_f32(f)) for f in out] == [tuple(_f32(FRAMES[1])), tuple(_f32(FRAMES[0]))]
    assert parser.bad_frames == 1


def test_ascii_parser_accepts_commas_and_crlf_and_counts_bad_lines() -> None:
    comma_line = (",".join(f"{v:.3f}" for v in FRAMES[1]) + "\r\n").encode()
    stream = (
        b"7.0 8.0\n"  # the port opened mid-line: discarded, not counted
        + encode_ascii_frame(FRAMES[0])
        + comma_line
        + b"1 2 3\n"  # too few values
        + b"\n"  # empty: skipped
        + (" ".join(["x"] * 27) + "\n").encode()  # not numbers
        + (" ".join(["inf"] * 27) + "\n").encode()  # not finite
        + b"\xff\xfe" * 700  # an over-long run without a newline
        + b"\n"
        + encode_ascii_frame(FRAMES[2])
    )
    parser = AsciiFrameParser()
    out: list[tuple[float, ...]] = []
    for i in range(0, len(stream), 97):
        out += parser.feed(stream[i : i + 97])
    np.testing.assert_allclose(np.array(out), np.array(FRAMES[:3]), atol=1e-3)
    assert parser.bad_frames == 4


# -- the driver over a pseudo-terminal -------------------------------------------------------------


@pytest.fixture
def pty() -> Iterator[PtyDevice]:
    device = PtyDevice()
    yield device
    device.close()


def _read_until(
    sensor: SerialTactileSensor, count: int, timeout_s: float = 3.0
) -> list[tuple[int, tuple[float, ...]]]:
    out: list[tuple[int, tuple[float, ...]]] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < count and time.monotonic() < deadline:
        out += sensor.read_frames()
    return out


@pytest.mark.parametrize("fmt", ["ascii", "binary"])
def test_driver_reads_a_stream_with_garbage_and_partial_frames(pty: PtyDevice, fmt: str) -> None:
    sensor = SerialTactileSensor(TactileConfig(port=pty.path, format=fmt))  # type: ignore[arg-type]
    sensor.connect()
    try:
        emu = TactileEmulator(pty, fmt=fmt)
        frames = [emu.encode(f) for f in FRAMES]
        pty.write(frames[7][5:])  # the tail of a frame sent before we listened
        pty.write(frames[0])
        time.sleep(0.02)
        pty.write(frames[1][:30])  # a frame split across reads
        time.sleep(0.02)
        pty.write(frames[1][30:] + b"\x00garbage\x13\n" + frames[2])
        bad = _bad_crc(frames[3]) if fmt == "binary" else frames[3][:40] + b"\n"
        pty.write(bad + frames[4])
        got = _read_until(sensor, 4)
        values = np.array([v for _, v in got])
        np.testing.assert_allclose(values, np.array([FRAMES[i] for i in (0, 1, 2, 4)]), atol=1e-3)
        assert sensor.bad_frames == 2
        times = [t for t, _ in got]
        assert times == sorted(times)
    finally:
        sensor.close()


def test_driver_applies_per_channel_scale(pty: PtyDevice) -> None:
    scale = tuple(0.5 + 0.1 * c for c in range(27))
    sensor = SerialTactileSensor(
        TactileConfig(port=pty.path, format="binary", scale_ut_per_count=scale)
    )
    sensor.connect()
    try:
        pty.write(encode_binary_frame(FRAMES[0]) + encode_binary_frame(FRAMES[1]))
        got = _read_until(sensor, 2)
        np.testing.assert_allclose(got[1][1], _f32(FRAMES[1]) * np.array(scale), rtol=1e-6)
    finally:
        sensor.close()


def test_driver_raises_device_error_when_the_skin_is_unplugged(pty: PtyDevice) -> None:
    sensor = SerialTactileSensor(TactileConfig(port=pty.path, format="binary", rate_hz=50.0))
    sensor.connect()
    emu = TactileEmulator(pty, fmt="binary", rate_hz=50.0).start()
    try:
        assert len(_read_until(sensor, 3)) >= 3
        emu.unplug()
        with pytest.raises(DeviceError, match=rf"tactile skin on {pty.path}: port lost"):
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                sensor.read_frames()
    finally:
        emu.stop()
        sensor.close()


def test_driver_flush_discards_stale_bytes(pty: PtyDevice) -> None:
    sensor = SerialTactileSensor(TactileConfig(port=pty.path, format="binary"))
    sensor.connect()
    try:
        pty.write(encode_binary_frame(FRAMES[0]) * 3)
        time.sleep(0.05)
        sensor.flush()
        pty.write(encode_binary_frame(FRAMES[1]))
        got = _read_until(sensor, 1)
        assert len(got) == 1
        np.testing.assert_array_equal(_f32(got[0][1]), _f32(FRAMES[1]))
    finally:
        sensor.close()


def test_opening_a_missing_port_names_the_device() -> None:
    sensor = SerialTactileSensor(TactileConfig(port="/dev/does-not-exist", format="ascii"))
    with pytest.raises(
        DeviceError, match=r"tactile skin on /dev/does-not-exist: cannot open serial port"
    ):
        sensor.connect()
