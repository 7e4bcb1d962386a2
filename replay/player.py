"""Playing a trial log in log-time order, one tactile step at a time, causally.

:func:`play` walks a :class:`schemas.log.TrialLog`'s messages in log-time order (the reader's
stable sort: file order on equal times) and keeps the newest sample of each stream. Every
message is yielded (views show all of them); a tactile frame also yields a :class:`Step` built
from what was logged *before* it: the newest camera frame, pump state, measured grip force and
phase that precede the frame in log order (the grip force as the model reads it: the mean of
the readings over the checkpoint's window, :class:`schemas.grip.GripWindow`). Nothing logged later can reach a step, so an estimate made from a step is
what the robot could have computed at that moment.

Ground truth is not part of a step: it is for scoring only (:func:`ground_truth_at`), never an
input.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from schemas import topics as T
from schemas.errors import LogError
from schemas.grip import GripWindow
from schemas.log import LogMessage, TrialLog
from schemas.tactile import N_CHANNELS


@dataclass(frozen=True, slots=True)
class Step:
    """One tactile step with the causal context the estimator and controllers may use."""

    index: int
    """0-based count of tactile frames so far."""
    time_ns: int
    """The tactile frame's log time."""
    tactile_ut: np.ndarray
    """(27,) float32, microtesla, schemas.tactile order."""
    image: bytes | None
    """The newest camera frame's JPEG bytes logged before this step (None: none yet)."""
    image_time_ns: int | None
    pump_on: bool
    """The pump's logged state (what it was doing, whoever commanded it)."""
    flow_ml_s: float
    phase: str
    """The protocol phase the step falls in ("" before the first phase event)."""
    grip_force_n: float = math.nan
    """The gripper's measured force logged before this step, N, as the model reads it: the mean
    of the readings in the grip window (:mod:`schemas.grip`; NaN: none yet)."""
    phase_since_ns: int | None = None
    """Log time of the event that began ``phase`` (None before the first phase event)."""


def require_topics(
    log: TrialLog, *, image: bool, tactile: bool = True, gripper: bool = False
) -> None:
    """Refuse a log that cannot drive the estimator: no tactile frames, no camera frames for a
    model that uses images, or no gripper states for a model that reads the grip force. Raises
    :class:`LogError` naming what is missing."""
    counts = log.counts()
    missing = []
    if tactile and not counts.get(T.TACTILE):
        missing.append(T.TACTILE)
    if image and not counts.get(T.CAMERA):
        missing.append(T.CAMERA)
    if gripper and not counts.get(T.GRIPPER_STATE):
        missing.append(T.GRIPPER_STATE)
    if missing:
        present = ", ".join(sorted(counts)) or "none"
        raise LogError(
            log.path,
            f"no messages on {' and '.join(missing)}; the estimator needs them "
            f"(topics in this log: {present})",
        )


def play(
    log: TrialLog,
    *,
    realtime: bool = False,
    topics: Iterable[str] | None = None,
    grip_window_s: float = 0.0,
) -> Iterator[tuple[LogMessage, Step | None]]:
    """Every message in log-time order, with a :class:`Step` for each tactile frame.

    ``realtime``: pace the messages to their log times (wall clock), as the rig produced them.
    ``grip_window_s``: a step's grip force is the mean of the gripper's readings over this
    window (the estimator's :attr:`~replay.estimator.Estimator.grip_window_s`; 0: the newest).
    ``topics``: read only these (the tactile topic among them for any step; a step's context
    from a topic left out stays empty). Raises :class:`LogError` for a tactile frame without 27
    values.
    """
    image: bytes | None = None
    image_time: int | None = None
    pump_on, flow = False, 0.0
    grip = GripWindow(grip_window_s)
    phase, phase_since = "", None
    index = 0
    wall0 = time.monotonic_ns()
    log0: int | None = None
    for item in log.messages(topics):
        if realtime:
            if log0 is None:
                log0 = item.log_time_ns
            ahead_ns = (item.log_time_ns - log0) - (time.monotonic_ns() - wall0)
            if ahead_ns > 0:
                time.sleep(ahead_ns / 1e9)
        msg = item.message
        step = None
        if item.topic == T.TACTILE:
            flux = np.asarray(msg.flux_ut, dtype=np.float32)
            if flux.shape != (N_CHANNELS,):
                raise LogError(
                    log.path,
                    f"tactile frame at {item.log_time_ns} ns has {flux.size} values, "
                    f"expected {N_CHANNELS}",
                )
            step = Step(
                index,
                item.log_time_ns,
                flux,
                image,
                image_time,
                pump_on,
                flow,
                phase,
                grip.value(item.log_time_ns),
                phase_since,
            )
            index += 1
        elif item.topic == T.CAMERA:
            image, image_time = bytes(msg.data), item.log_time_ns
        elif item.topic == T.PUMP_STATE:
            pump_on, flow = bool(msg.on), float(msg.commanded_flow_ml_s)
        elif item.topic == T.GRIPPER_STATE:
            grip.add(item.log_time_ns, float(msg.force_n))
        elif item.topic == T.EVENTS and msg.kind == msg.PHASE:
            phase, phase_since = msg.phase, item.log_time_ns
        yield item, step


def ground_truth_series(log: TrialLog) -> tuple[np.ndarray, np.ndarray]:
    """The log's ground-truth volume as (log times ns, volumes ml), in log order."""
    times, volumes = [], []
    for item in log.messages([T.GROUND_TRUTH]):
        times.append(item.log_time_ns)
        volumes.append(item.message.volume_ml)
    return np.asarray(times, dtype=np.int64), np.asarray(volumes, dtype=np.float64)


def ground_truth_at(times_ns: np.ndarray, gt_times_ns: np.ndarray, gt_ml: np.ndarray) -> np.ndarray:
    """Ground truth interpolated linearly at ``times_ns`` (for scoring); NaN outside its span."""
    t = np.asarray(times_ns, dtype=np.int64)
    if gt_times_ns.size == 0:
        return np.full(t.shape, np.nan)
    base = gt_times_ns[0]
    out = np.interp((t - base).astype(np.float64), (gt_times_ns - base).astype(np.float64), gt_ml)
    outside = (t < gt_times_ns[0]) | (t > gt_times_ns[-1])
    out[outside] = np.nan
    return out


def grasp_force_n(log: TrialLog) -> float | None:
    """The grip force the protocol closed the gripper with (its first closing command), N."""
    for item in log.messages([T.GRIPPER_COMMAND]):
        msg = item.message
        if msg.source == "protocol" and msg.plan != "open" and msg.force_n > 0:
            return float(msg.force_n)
    return None
