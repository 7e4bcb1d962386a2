"""The batch progress display on stderr: trial n of N, rates per stream, drops, time left.

On a terminal one status line is redrawn twice a second while a trial records; otherwise (a
pipe, a log file) one line is printed per finished trial. Rates are per second of log time over
the current trial, i.e. what the log will hold (30 Hz camera, 10 Hz tactile at nominal rates);
the simulated rig's speed-up over the wall clock is shown beside them.
"""

from __future__ import annotations

import threading
import time
from typing import TextIO

from recorder.session import TrialResult
from recorder.writer_thread import StreamStats
from schemas.cli import format_duration
from schemas.topics import CAMERA, GRIPPER_STATE, TACTILE

_SHOWN = ((CAMERA, "camera"), (TACTILE, "tactile"), (GRIPPER_STATE, "gripper"))
_REDRAW_S = 0.5


class Progress:
    """Call :meth:`begin`, then :meth:`trial_started` / :meth:`trial_done` per trial, then
    :meth:`end`. Never raises into the recording: a broken stream silences it."""

    def __init__(
        self,
        *,
        total: int,
        pending: int,
        stream: TextIO,
        enabled: bool = True,
        hold_s: float = 5.0,
    ) -> None:
        self._total = total
        self._pending = pending
        self._stream = stream
        self._enabled = enabled
        self._tty = enabled and _isatty(stream)
        self._t0 = time.monotonic()
        self._done = 0
        self._done_wall_s = 0.0
        self._index = 0
        self._stats: StreamStats | None = None
        self._trial_t0 = 0.0
        self._ticker: threading.Thread | None = None
        self._ticking = threading.Event()
        self._lock = threading.Lock()

    def begin(self, *, seed: int, skipped: int) -> None:
        extra = f", {skipped} already recorded" if skipped else ""
        self._print(f"recording {self._pending} of {self._total} trials (batch seed {seed}{extra})")

    def trial_started(self, index: int, stats: StreamStats) -> None:
        self._index = index
        self._stats = stats
        self._trial_t0 = time.monotonic()
        if self._tty:
            self._ticking.set()
            if self._ticker is None:
                self._ticker = threading.Thread(target=self._tick, name="progress", daemon=True)
                self._ticker.start()

    def trial_done(self, result: TrialResult) -> None:
        self._ticking.clear()
        self._done += 1
        self._done_wall_s += result.wall_s
        counts = sum(result.outcome.counts.values())
        drops = sum(result.outcome.drops.values())
        line = (
            f"{self._position()} {result.metadata.trial_id} {result.status}: {counts} messages "
            f"({self._rates()}), {drops} dropped, {result.wall_s:.1f} s wall | {self._times()}"
        )
        if result.status != "complete":
            line += f" | {result.outcome.reason}"
        self._print(line)

    def end(self) -> None:
        self._ticking.clear()
        self._enabled = False

    # internals
    def _position(self) -> str:
        return f"trial {self._index + 1}/{self._total}"

    def _times(self) -> str:
        elapsed = time.monotonic() - self._t0
        left = self._pending - self._done
        # Mid-trial, the current trial's elapsed time already counts against what is left.
        running = time.monotonic() - self._trial_t0 if self._ticking.is_set() else 0.0
        mean = self._done_wall_s / self._done if self._done else 0.0
        remaining = f"~{format_duration(mean * left - running)}" if self._done else "?"
        return f"elapsed {format_duration(elapsed)}, remaining {remaining}"

    def _rates(self) -> str:
        stats = self._stats
        if stats is None:
            return ""
        return ", ".join(f"{name} {stats.rate_hz(topic):.1f} Hz" for topic, name in _SHOWN)

    def _status(self) -> str:
        stats = self._stats
        if stats is None:
            return ""
        rates = self._rates()
        drops = sum(stats.drops.values())
        span_ns = max(stats.last_ns.values(), default=0) - min(stats.first_ns.values(), default=0)
        wall = time.monotonic() - self._trial_t0
        speed = f" (x{span_ns / 1e9 / wall:.1f})" if wall > 0 and span_ns > 0 else ""
        return (
            f"{self._position()} | {rates} | drops {drops} | {span_ns / 1e9:.1f} s of log time"
            f"{speed}"
            f" | {self._times()}"
        )

    def _tick(self) -> None:
        while self._enabled:
            if self._ticking.wait(timeout=_REDRAW_S) and self._ticking.is_set():
                self._redraw(self._status())
                time.sleep(_REDRAW_S)

    def _redraw(self, line: str) -> None:
        with self._lock:
            if not (self._enabled and self._ticking.is_set()):
                return
            try:
                self._stream.write("\r\x1b[K" + line)
                self._stream.flush()
            except (OSError, ValueError):
                self._enabled = False

    def _print(self, line: str) -> None:
        if not self._enabled:
            return
        with self._lock:
            try:
                self._stream.write(("\r\x1b[K" if self._tty else "") + line + "\n")
                self._stream.flush()
            except (OSError, ValueError):
                self._enabled = False


def _isatty(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False
