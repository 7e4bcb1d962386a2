"""The grip force a model reads: the mean of the gripper's readings over a short window.

A model that reads the gripper's measured force (the ``poly2`` tactile branch appends it to the
skin's 27 values) multiplies the reading's noise by its grip coefficient: the skin's Bx grows
with the grip as well as with the carried weight, so the law leans on the grip value, and one
reading's noise (0.05 N on the simulated rig) moves a single-frame estimate by about 1 ml. The
force loop holds the grip near its setpoint during a hold or a fill, so the mean of the readings
over the last :data:`GRIP_WINDOW_S` keeps the grip and drops most of that noise (measured in
docs/training.md, "The grip force input").

The window is a property of the dataset (its manifest's ``grip_window_s``, the labeler's
``--grip-window-s``) and of every model trained on it (the checkpoint's ``grip_window_s``): the
labeler computes the column with :func:`grip_window_means`, an estimator at run time with a
:class:`GripWindow` of the checkpoint's window, and the two agree value for value. A window of 0
is the newest reading at or before the frame (datasets and checkpoints from before the window
read as 0).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Final

import numpy as np

GRIP_WINDOW_S: Final = 0.5
"""Readings logged in ``[t - 0.5 s, t)`` are averaged for the frame at ``t``: 5 readings of the
simulated gripper's 10 Hz state, long against the 0.08 s force loop and short against the
grasp controller's plan changes (whose first second the controllers coast through)."""

MAX_GRIP_WINDOW_S: Final = 10.0


def check_window(window_s: float) -> float:
    """``window_s`` as a float; ValueError unless it is finite and in [0, 10] s."""
    value = float(window_s)
    if not (math.isfinite(value) and 0.0 <= value <= MAX_GRIP_WINDOW_S):
        raise ValueError(f"grip window {window_s!r} s: give 0 to {MAX_GRIP_WINDOW_S:g} s")
    return value


def _window_ns(window_s: float) -> int:
    return round(check_window(window_s) * 1e9)


def grip_window_means(
    times_ns: np.ndarray, forces_n: np.ndarray, at_ns: np.ndarray, window_s: float
) -> np.ndarray:
    """For each time in ``at_ns``, the mean of the finite readings logged in
    ``[at - window, at)``, float64: strictly before the frame, as a controller holding the frame
    has them (a rig publishes the skin's frame and the gripper's state of one tick in either
    order). Where the window holds none (window 0, or a gap in the gripper's stream), the newest
    finite reading before ``at``; NaN before the first. ``times_ns`` need not be sorted."""
    width = _window_ns(window_s)
    t = np.asarray(times_ns, dtype=np.int64)
    f = np.asarray(forces_n, dtype=np.float64)
    keep = np.isfinite(f)
    t, f = t[keep], f[keep]
    order = np.argsort(t, kind="stable")
    t, f = t[order], f[order]
    at = np.asarray(at_ns, dtype=np.int64)
    hi = np.searchsorted(t, at, side="left")  # readings [lo, hi) are in the window
    out = np.full(at.shape, np.nan)
    has = hi > 0
    out[has] = f[hi[has] - 1]
    if width == 0:
        return out
    lo = np.searchsorted(t, at - width, side="left")
    for k in np.flatnonzero(hi > lo):  # the same numpy mean as GripWindow: equal values
        out.flat[k] = f[lo.flat[k] : hi.flat[k]].mean()
    return out


class GripWindow:
    """The same mean kept live: :meth:`add` each reading as it arrives (in log-time order),
    :meth:`value` at a frame's time. Used by the replay and the closed loop."""

    def __init__(self, window_s: float = GRIP_WINDOW_S) -> None:
        self._width = _window_ns(window_s)
        self._readings: deque[tuple[int, float]] = deque()

    def add(self, time_ns: int, force_n: float) -> None:
        force = float(force_n)
        if math.isfinite(force):
            self._readings.append((int(time_ns), force))

    def value(self, at_ns: int) -> float:
        """The mean of the readings added with a time in ``[at - window, at)``; without one
        there, the newest reading before ``at`` (NaN: none yet). Older readings are dropped as
        they fall out of the window, the newest before it kept."""
        readings = self._readings
        start = at_ns - self._width
        while len(readings) > 1 and readings[1][0] < start:
            readings.popleft()
        values = [f for t, f in readings if start <= t < at_ns]
        if values:
            return float(np.mean(np.asarray(values, dtype=np.float64)))
        older = [f for t, f in readings if t < at_ns]
        return older[-1] if older else math.nan
