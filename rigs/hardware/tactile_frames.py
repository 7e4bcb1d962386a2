"""Frame formats of the magnetic skin's serial stream, and incremental parsers for them.

Both formats carry the 27 values of one frame in the channel order of :mod:`schemas.tactile`.

``ascii``: one line per frame, 27 decimal numbers separated by spaces, tabs or commas, ending
in ``\\n`` (a ``\\r`` before it is ignored). Empty lines are skipped.

``binary`` (112 bytes per frame, as magnetometer-array firmwares stream raw floats)::

    offset  size  content
    0       2     sync marker 0xAA 0x55
    2       108   27 x float32, little-endian
    110     2     CRC-16/CCITT-FALSE of bytes 2..109 (poly 0x1021, init 0xFFFF, no
                  reflection, no final xor), little-endian

A parser is fed whatever bytes the port delivered and returns the complete frames among them;
it never blocks and keeps an incomplete tail for the next call. ``bad_frames`` counts losses of
synchronisation: a line that is not 27 finite numbers, an over-long line, a frame whose CRC
fails or whose values are not finite, or bytes between frames that belong to no frame (a run
of garbage counts once, however long). Bytes before the first good frame after a
:meth:`reset` are discarded without counting: a port opened mid-stream always starts
mid-frame.
"""

from __future__ import annotations

import binascii
import math
import re
import struct
from typing import Final, Protocol

from schemas.tactile import N_CHANNELS

SYNC: Final = b"\xaa\x55"
_PAYLOAD: Final = struct.Struct(f"<{N_CHANNELS}f")
_CRC: Final = struct.Struct("<H")
BINARY_FRAME_BYTES: Final = len(SYNC) + _PAYLOAD.size + _CRC.size  # 112
MAX_LINE_BYTES: Final = 1024
_SEPARATORS: Final = re.compile(rb"[,\s]+")


def crc16_ccitt(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (check value 0x29B1 for b"123456789")."""
    return binascii.crc_hqx(data, 0xFFFF)


def encode_binary_frame(values: list[float] | tuple[float, ...]) -> bytes:
    """One binary frame of 27 values (what the firmware sends)."""
    payload = _PAYLOAD.pack(*values)
    return SYNC + payload + _CRC.pack(crc16_ccitt(payload))


def encode_ascii_frame(values: list[float] | tuple[float, ...]) -> bytes:
    """One ASCII frame: 27 numbers, space-separated, newline-terminated."""
    if len(values) != N_CHANNELS:
        raise ValueError(f"expected {N_CHANNELS} values, got {len(values)}")
    return (" ".join(f"{v:.3f}" for v in values) + "\n").encode("ascii")


class FrameParser(Protocol):
    bad_frames: int

    def feed(self, data: bytes) -> list[tuple[float, ...]]:
        """Append ``data``; return the frames completed by it, oldest first."""
        ...

    def reset(self) -> None:
        """Forget buffered bytes (after flushing the port); the next partial frame is not bad."""
        ...


class BinaryFrameParser:
    """Parser for the ``binary`` format; resynchronises on the next sync marker."""

    def __init__(self) -> None:
        self.bad_frames = 0
        self._buf = bytearray()
        self._synced = False

    def reset(self) -> None:
        self._buf.clear()
        self._synced = False

    def feed(self, data: bytes) -> list[tuple[float, ...]]:
        buf = self._buf
        buf += data
        frames: list[tuple[float, ...]] = []
        while True:
            start = buf.find(SYNC)
            if start < 0:
                keep = 1 if buf.endswith(SYNC[:1]) else 0  # half a marker may follow
                if len(buf) > keep:
                    self._lose_sync()
                    del buf[: len(buf) - keep]
                return frames
            if start > 0:
                self._lose_sync()
                del buf[:start]
            if len(buf) < BINARY_FRAME_BYTES:
                return frames
            payload = bytes(buf[2 : 2 + _PAYLOAD.size])
            (crc,) = _CRC.unpack_from(buf, 2 + _PAYLOAD.size)
            values = _PAYLOAD.unpack(payload) if crc == crc16_ccitt(payload) else None
            if values is not None and all(math.isfinite(v) for v in values):
                frames.append(values)
                self._synced = True
                del buf[:BINARY_FRAME_BYTES]
            else:
                # A false marker inside garbage, or a damaged frame: look again one byte on.
                self._lose_sync()
                del buf[:1]

    def _lose_sync(self) -> None:
        if self._synced:
            self.bad_frames += 1
            self._synced = False


class AsciiFrameParser:
    """Parser for the ``ascii`` format; every newline is a chance to resynchronise."""

    def __init__(self) -> None:
        self.bad_frames = 0
        self._buf = bytearray()
        self._skip_first = True
        self._overlong = False

    def reset(self) -> None:
        self._buf.clear()
        self._skip_first = True
        self._overlong = False

    def feed(self, data: bytes) -> list[tuple[float, ...]]:
        buf = self._buf
        buf += data
        frames: list[tuple[float, ...]] = []
        while (end := buf.find(b"\n")) >= 0:
            line = bytes(buf[:end])
            del buf[: end + 1]
            if self._skip_first:
                self._skip_first = False
                self._overlong = False
                continue
            if self._overlong:
                self._overlong = False  # already counted when it grew too long
                continue
            if not line.strip():
                continue
            values = _parse_line(line)
            if values is None:
                self.bad_frames += 1
            else:
                frames.append(values)
        if len(buf) > MAX_LINE_BYTES:
            if not (self._overlong or self._skip_first):
                self.bad_frames += 1
            self._overlong = True
            buf.clear()
        return frames


def _parse_line(line: bytes) -> tuple[float, ...] | None:
    fields = _SEPARATORS.split(line.strip())
    if len(fields) != N_CHANNELS:
        return None
    try:
        values = tuple(float(f) for f in fields)
    except ValueError:
        return None
    return values if all(math.isfinite(v) for v in values) else None


def make_parser(fmt: str) -> FrameParser:
    """The parser for a ``[tactile] format`` value ("ascii" or "binary")."""
    if fmt == "ascii":
        return AsciiFrameParser()
    if fmt == "binary":
        return BinaryFrameParser()
    raise ValueError(f"unknown tactile frame format {fmt!r}")
