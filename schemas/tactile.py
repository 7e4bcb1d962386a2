"""The tactile channel order, defined once for every package.

The skin is a 3x3 grid of Hall taxels. A frame is 27 float32 values in microtesla, taxel-major:
taxel ``k = 3 * row + col`` (row-major; row 0 is the row nearest the top edge of the fingertip,
col 0 the column nearest the palm side) occupies values ``[3k, 3k + 1, 3k + 2] = (Bx, By, Bz)``.
Bx points along gravity (down), By along the finger's lateral axis, Bz normal to the skin, out of it.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Final

import numpy as np

ROWS: Final = 3
COLS: Final = 3
N_TAXELS: Final = ROWS * COLS
AXES: Final = ("x", "y", "z")
N_CHANNELS: Final = N_TAXELS * len(AXES)  # 27

#: Channel names in frame order: "t0_bx", "t0_by", "t0_bz", "t1_bx", ...
CHANNEL_NAMES: Final[tuple[str, ...]] = tuple(
    f"t{k}_b{axis}" for k in range(N_TAXELS) for axis in AXES
)


def channel_index(taxel: int, axis: str) -> int:
    """Index into a 27-value frame of ``axis`` ("x", "y" or "z") of taxel ``taxel`` (0-8)."""
    if not 0 <= taxel < N_TAXELS:
        raise ValueError(f"taxel {taxel} outside 0..{N_TAXELS - 1}")
    return 3 * taxel + AXES.index(axis)


def as_grid(frame: np.ndarray) -> np.ndarray:
    """Reshape ``(..., 27)`` frames to ``(..., 3 rows, 3 cols, 3 axes)``."""
    frame = np.asarray(frame)
    if frame.shape[-1] != N_CHANNELS:
        raise ValueError(f"expected {N_CHANNELS} tactile values, got {frame.shape[-1]}")
    return frame.reshape(*frame.shape[:-1], ROWS, COLS, len(AXES))


#: Indices of Bx / By / Bz for the nine taxels, in taxel order.
BX: Final = tuple(range(0, N_CHANNELS, 3))
BY: Final = tuple(range(1, N_CHANNELS, 3))
BZ: Final = tuple(range(2, N_CHANNELS, 3))


# -- the skin's pre-contact baseline (tare) ----------------------------------------------------

#: The protocol phase whose tactile frames are the skin's baseline: gripper open, nothing touching.
BASELINE_PHASE: Final = "approach"
#: Tactile frames the protocol guarantees in the baseline phase before the fingers close.
MIN_BASELINE_FRAMES: Final = 5


def pre_contact_baseline(frames_ut: np.ndarray) -> np.ndarray:
    """The skin's baseline: the per-channel median of the pre-contact frames, float32 ``(27,)``.

    ``frames_ut`` is ``(n, 27)`` microtesla, the frames logged in :data:`BASELINE_PHASE`. The
    median ignores a read glitch among them. Non-finite frames are dropped first. Raises
    ValueError when no finite frame is left (a log without an approach phase has no baseline).
    """
    frames = np.asarray(frames_ut, dtype=np.float64).reshape(-1, N_CHANNELS)
    frames = frames[np.isfinite(frames).all(axis=1)]
    if len(frames) == 0:
        raise ValueError("no finite pre-contact tactile frame to take a baseline from")
    return np.median(frames, axis=0).astype(np.float32)


def contact_time_ns(phase_events: Iterable[tuple[int, str]]) -> int | None:
    """When the fingers start to close: the log time of the first phase event
    (``(log_time_ns, phase)``) of a phase other than :data:`BASELINE_PHASE`; None without one."""
    later = [t for t, phase in phase_events if phase != BASELINE_PHASE]
    return min(later) if later else None


def baseline_frames(
    phases: np.ndarray, time_ns: np.ndarray, *, contact_ns: int | None
) -> np.ndarray:
    """Which tactile frames are the pre-contact baseline, as a bool mask: those whose current
    phase (``phases``, one per frame) is :data:`BASELINE_PHASE` and logged before
    ``contact_ns`` (:func:`contact_time_ns`; a frame logged at the very time of that event is
    not pre-contact). The labeler applies it to a whole log, the replay's tracker to the frames
    it collected once a later phase has begun; both then take :func:`pre_contact_baseline`."""
    mask = np.asarray(phases, dtype=object) == BASELINE_PHASE
    if contact_ns is not None:
        mask &= np.asarray(time_ns, dtype=np.int64) < contact_ns
    return np.asarray(mask, dtype=bool)


# -- read glitches -----------------------------------------------------------------------------

#: A channel that moves this far between consecutive frames (10 Hz) while the frame's other
#: channels stay within a quarter of it is a read glitch of that channel, not a change of load:
#: a load moves many channels together (the nine magnets share the pad). Measured on simulated
#: trials, the pouring jet's impact and the slosh move one or two channels by up to ~50 uT per
#: frame; read glitches are 45-300 uT (docs/simulation.md), so 80 uT catches most of them and
#: none of the dynamics.
GLITCH_JUMP_UT: Final = 80.0


def despike(
    previous_ut: np.ndarray, frame_ut: np.ndarray, *, jump_ut: float = GLITCH_JUMP_UT
) -> tuple[np.ndarray, np.ndarray]:
    """``(frame, replaced)``: ``frame_ut`` with its glitched channels set to the previous frame's
    values, and a ``(27,)`` bool mask of those channels (none replaced when one or two channels
    jump together with the rest of the frame, or when three or more jump at once: a real
    change). Causal: it needs only the previous (cleaned) frame."""
    prev = np.asarray(previous_ut, dtype=np.float32).reshape(N_CHANNELS)
    cur = np.asarray(frame_ut, dtype=np.float32).reshape(N_CHANNELS)
    step = np.abs(cur - prev)
    jumped = step > jump_ut
    n = int(jumped.sum())
    if n == 0 or n > 2 or not np.isfinite(step).all():
        return cur, np.zeros(N_CHANNELS, dtype=bool)
    if float(np.median(step[~jumped])) > jump_ut / 4:
        return cur, np.zeros(N_CHANNELS, dtype=bool)
    out = cur.copy()
    out[jumped] = prev[jumped]
    return out, jumped
