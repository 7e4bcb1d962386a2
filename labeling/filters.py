"""Which pairs lie near a slip or deformation.

The stable part of a grasp, which the labeler shares with the replay, is defined in
:mod:`schemas.events` (:func:`schemas.events.stable_window`, :func:`schemas.events.stable_mask`);
this module adds the labeler's own rule: a pair within ``window_ns`` of an event of one of
:data:`schemas.events.FLAG_KINDS` is flagged (docs/dataset.md, "Filters").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from schemas.events import EventMark


def near_events(
    time_ns: np.ndarray, events: Sequence[EventMark], *, kind: str, window_ns: int
) -> np.ndarray:
    """True where a time lies within ``window_ns`` (inclusive) of an event of ``kind``."""
    times = np.sort(np.array([e.log_time_ns for e in events if e.kind == kind], dtype=np.int64))
    time_ns = np.asarray(time_ns, dtype=np.int64)
    if times.size == 0:
        return np.zeros(time_ns.shape, dtype=bool)
    # The nearest event is the first at or after t or the last before it.
    right = np.searchsorted(times, time_ns, side="left")
    after = np.abs(times[np.clip(right, None, times.size - 1)] - time_ns)
    before = np.abs(time_ns - times[np.clip(right - 1, 0, None)])
    return np.asarray(np.minimum(after, before) <= window_ns, dtype=bool)
