"""Emulated serial devices: the tactile skin's stream, the pump controller, the balance."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

from rigs.hardware.emulators.pty import PtyDevice
from rigs.hardware.tactile_frames import encode_ascii_frame, encode_binary_frame
from schemas.tactile import N_CHANNELS

FrameSource = Callable[[int], tuple[float, ...]]


def default_frame(index: int) -> tuple[float, ...]:
    """A smooth, distinct pattern per frame: channel c of frame i is 100 sin(0.1 i + c) uT."""
    return tuple(100.0 * math.sin(0.1 * index + c) for c in range(N_CHANNELS))


class TactileEmulator:
    """Streams frames at ``rate_hz`` in ``fmt`` ("ascii" or "binary") on its own thread.

    ``sent`` keeps every frame written, in order; :meth:`inject` writes raw bytes (garbage,
    partial or damaged frames) between frames; :meth:`unplug` closes the device end.

    Two sensor faults, counted in frame slots (one per period, ``slots`` so far, whether
    written or not), each settable while streaming:

    - ``freeze_after`` = N: from slot N on, every frame is the same bytes as the last frame
      written before it (a frozen firmware repeating one line; with N = 0, the first frame);
    - ``silent_after`` = N: from slot N on, nothing is written for ``silent_frames`` slots
      (None: for good), with the port still open (a stalled firmware, a dead link), then the
      stream resumes with the frame of the slot it is at.
    """

    def __init__(
        self,
        port: PtyDevice,
        *,
        fmt: str,
        rate_hz: float = 10.0,
        frame: FrameSource = default_frame,
        freeze_after: int | None = None,
        silent_after: int | None = None,
        silent_frames: int | None = None,
    ) -> None:
        self.port = port
        self.fmt = fmt
        self.rate_hz = rate_hz
        self.frame = frame
        self.freeze_after = freeze_after
        self.silent_after = silent_after
        self.silent_frames = silent_frames
        self.sent: list[tuple[float, ...]] = []
        self.slots = 0
        """Frame periods elapsed (the index of the next slot)."""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tactile emulator", daemon=True)

    def encode(self, values: tuple[float, ...]) -> bytes:
        if self.fmt == "binary":
            return encode_binary_frame(values)
        return encode_ascii_frame(values)

    def start(self) -> TactileEmulator:
        self._thread.start()
        return self

    def inject(self, data: bytes) -> None:
        self.port.write(data)

    def unplug(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.port.unplug()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def _silent(self, slot: int) -> bool:
        after, length = self.silent_after, self.silent_frames
        return after is not None and slot >= after and (length is None or slot < after + length)

    def _run(self) -> None:
        period_s = 1.0 / self.rate_hz
        due = time.monotonic()
        held: tuple[bytes, tuple[float, ...]] | None = None
        while not self._stop.is_set():
            slot = self.slots
            if not self._silent(slot):
                frozen = self.freeze_after is not None and slot >= self.freeze_after
                if not frozen or held is None:
                    values = tuple(float(v) for v in self.frame(slot))
                    held = (self.encode(values), values)
                data, values = held
                try:
                    self.port.write(data)
                except OSError:
                    return
                self.sent.append(values)
            self.slots = slot + 1
            due += period_s
            self._stop.wait(max(0.0, due - time.monotonic()))


class _LineDevice:
    """A device that answers one line per request line, on its own thread."""

    def __init__(self, port: PtyDevice, name: str) -> None:
        self.port = port
        self.requests: list[str] = []
        self.silent = False
        """True: read requests but never answer (a hung controller)."""
        self._buf = bytearray()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def answer(self, request: str) -> str:
        raise NotImplementedError

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            data = self.port.read(0.02)
            if not data:
                if self.port.closed:
                    return
                continue
            self._buf += data
            while (end := self._buf.find(b"\n")) >= 0:
                line = self._buf[:end].decode("ascii", errors="replace").strip()
                del self._buf[: end + 1]
                if not line:
                    continue
                self.requests.append(line)
                if self.silent:
                    continue
                try:
                    self.port.write(f"{self.answer(line)}\r\n".encode("ascii"))
                except OSError:
                    return


class PumpEmulator(_LineDevice):
    """The pump controller's line protocol (see :mod:`rigs.hardware.pump`).

    ``banner`` lines (``#`` log output) are sent before each reply when set, to check that
    the driver skips them.
    """

    def __init__(
        self, port: PtyDevice, *, identity: str = "VTPUMP 1.0", max_flow_ml_s: float = 20.0
    ) -> None:
        self.identity = identity
        self.max_flow_ml_s = max_flow_ml_s
        self.on = False
        self.flow_ml_s = 0.0
        self.banner = ""
        super().__init__(port, "pump emulator")

    def answer(self, request: str) -> str:
        prefix = f"# {self.banner}\r\n" if self.banner else ""
        return prefix + self._answer(request)

    def _answer(self, request: str) -> str:
        word, _, arg = request.partition(" ")
        if word == "ID" and not arg:
            return f"OK {self.identity}"
        if word == "ON" and not arg:
            self.on = True
            return "OK ON"
        if word == "OFF" and not arg:
            self.on = False
            return "OK OFF"
        if word == "STATE" and not arg:
            return f"OK {'ON' if self.on else 'OFF'} {self.flow_ml_s:.2f}"
        if word == "FLOW":
            try:
                flow = float(arg)
            except ValueError:
                return f"ERR ARG not a number: {arg!r}"
            if not 0.0 <= flow <= self.max_flow_ml_s:
                return f"ERR RANGE flow {flow:.2f} outside 0..{self.max_flow_ml_s:.2f}"
            self.flow_ml_s = flow
            return f"OK FLOW {flow:.2f}"
        return f"ERR CMD unknown command {request!r}"


class ScaleEmulator(_LineDevice):
    """An A&D-style balance: answers ``Q`` with ``ST,+00123.45  g``.

    The first ``unstable_replies`` answers are ``US`` (still settling); ``unit`` can be
    changed to check the driver refuses non-gram readings.
    """

    def __init__(self, port: PtyDevice, *, grams: float, unstable_replies: int = 0) -> None:
        self.grams = grams
        self.unstable_replies = unstable_replies
        self.unit = "g"
        super().__init__(port, "scale emulator")

    def answer(self, request: str) -> str:
        if request != "Q":
            return "EC,E01"
        header = "ST"
        if self.unstable_replies > 0:
            self.unstable_replies -= 1
            header = "US"
        return f"{header},{self.grams:+09.2f} {self.unit:>2}"
