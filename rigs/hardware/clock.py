"""The hardware rig's clock: monotonic, anchored to wall time at trial start.

Log times must never jump (an NTP step or a manual clock change mid-trial would reorder
samples), yet they should read as wall-clock times. :class:`MonotonicClock` reads
``time.monotonic_ns()`` and adds the offset to ``time.time_ns()`` measured once, at
:meth:`MonotonicClock.anchor` (the rig anchors at each trial start). On Linux
``time.monotonic_ns`` is ``CLOCK_MONOTONIC``, the clock V4L2 stamps camera buffers with, so
device timestamps in that clock map exactly (:meth:`MonotonicClock.from_monotonic_ns`).
"""

from __future__ import annotations

import time


class MonotonicClock:
    """``now_ns() = anchor_wall_ns + (monotonic_ns() - anchor_mono_ns)``; integer ns since epoch."""

    def __init__(self) -> None:
        self._anchor: tuple[int, int] = (0, 0)
        self.anchor()

    def anchor(self) -> None:
        """Re-read wall time; log times from here on are monotonic from it."""
        mono = time.monotonic_ns()
        wall = time.time_ns()
        self._anchor = (wall, mono)  # one tuple, so readers never see half an update

    @property
    def anchor_wall_ns(self) -> int:
        return self._anchor[0]

    def now_ns(self) -> int:
        wall, mono = self._anchor
        return wall + (time.monotonic_ns() - mono)

    def from_monotonic_ns(self, monotonic_ns: int) -> int:
        """Map a ``CLOCK_MONOTONIC`` reading (ns) to log time."""
        wall, mono = self._anchor
        return wall + (monotonic_ns - mono)
