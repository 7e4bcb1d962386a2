"""The skin's pre-contact baseline, captured by the estimator from the steps it is fed.

A model trained on the ``tared`` tactile input (``training.checkpoint.ModelInfo.tactile_input``)
reads the 27 skin values minus the grasp's pre-contact baseline. The labeler takes that baseline,
for every trial, as :func:`schemas.tactile.pre_contact_baseline` (the per-channel median) of the
frames :func:`schemas.tactile.baseline_frames` picks: those logged in
:data:`schemas.tactile.BASELINE_PHASE` (``approach``: the gripper open, nothing touching the
skin) before the first event of another phase, in log time (a frame logged at the very time of
the close event is not one of them). :class:`BaselineTracker` applies that rule step by step,
causally: it collects the frames of the steps whose phase is the baseline phase; the first step
of another phase closes it, keeping the frames the rule picks, and from then on its baseline is
fixed and equal to the labeler's. Only a step after the fingers closed uses it (the estimator
runs once the cup is held). A replay feeds it the log's steps (:func:`replay.player.play`); a
closed-loop fill feeds it the frames the rig publishes during the approach, classified by log
time as the player does (:class:`replay.fill.ClosedLoop`). The tracker only collects; the
subtraction is :func:`training.preprocess.tactile_input`, inside the estimator's call to
:func:`training.inference.predict`.
"""

from __future__ import annotations

import threading

import numpy as np

from replay.player import Step, play
from schemas import topics as T
from schemas.errors import VtError
from schemas.log import TrialLog
from schemas.tactile import (
    BASELINE_PHASE,
    MIN_BASELINE_FRAMES,
    N_CHANNELS,
    baseline_frames,
    pre_contact_baseline,
)


class NoBaselineError(VtError):
    """A model that reads the tared tactile input met a grasp without a pre-contact baseline."""


class BaselineTracker:
    """The pre-contact baseline of one trial, from its steps in log-time order.

    Thread-safe: a hardware rig publishes tactile frames on a capture thread while the fill hook
    reads the baseline on the protocol's thread.
    """

    def __init__(self) -> None:
        self._frames: list[np.ndarray] = []
        self._times: list[int] = []
        self._phases: list[str] = []
        self._closed = False
        self._baseline: np.ndarray | None = None
        self._lock = threading.Lock()

    def observe(self, step: Step) -> None:
        """Take a step's frame if it lies in the baseline phase before any other phase."""
        with self._lock:
            if self._closed:
                return
            if step.phase == BASELINE_PHASE:
                frame = np.asarray(step.tactile_ut, dtype=np.float32).reshape(N_CHANNELS)
                if np.isfinite(frame).all():  # as pre_contact_baseline: a glitch is dropped
                    self._frames.append(frame.copy())
                    self._times.append(step.time_ns)
                    self._phases.append(step.phase)
                    self._baseline = None
            elif step.phase:
                # The fingers began to close: the baseline is final. The labeler's rule picks
                # the frames (one logged at the time of that phase's event is not pre-contact).
                self._closed = True
                keep = np.flatnonzero(
                    baseline_frames(
                        np.asarray(self._phases, dtype=object),
                        np.asarray(self._times, dtype=np.int64),
                        contact_ns=step.phase_since_ns,
                    )
                )
                if len(keep) < len(self._frames):
                    self._frames = [self._frames[i] for i in keep]
                    self._times = [self._times[i] for i in keep]
                    self._phases = [self._phases[i] for i in keep]
                    self._baseline = None

    @property
    def frames(self) -> int:
        """Finite baseline-phase frames collected so far."""
        with self._lock:
            return len(self._frames)

    @property
    def final(self) -> bool:
        """A step of a later phase has arrived: no frame will be added."""
        with self._lock:
            return self._closed

    @property
    def short(self) -> bool:
        """Final with fewer frames than the protocol guarantees (the labeler notes the same)."""
        with self._lock:
            return self._closed and len(self._frames) < MIN_BASELINE_FRAMES

    def baseline_ut(self) -> np.ndarray | None:
        """``(27,)`` float32 microtesla, or None while no frame has been collected."""
        with self._lock:
            if not self._frames:
                return None
            if self._baseline is None:
                self._baseline = pre_contact_baseline(np.stack(self._frames))
            return self._baseline


def log_baseline(log: TrialLog) -> BaselineTracker:
    """The tracker after the tactile frames of a log's approach (only its tactile frames and
    events are read, up to the first step of a later phase)."""
    tracker = BaselineTracker()
    for _, step in play(log, topics=(T.TACTILE, T.EVENTS)):
        if step is None:
            continue
        tracker.observe(step)
        if tracker.final:
            break
    return tracker


def require_baseline(log: TrialLog, *, model_id: str) -> int:
    """Refuse, with one line, a log without a pre-contact baseline for a tared model; returns
    the number of baseline frames. Raises :class:`NoBaselineError`."""
    frames = log_baseline(log).frames
    if frames == 0:
        raise NoBaselineError(
            f"{log.path}: {model_id} reads the tared tactile input, but the log has no tactile "
            f"frame in the {BASELINE_PHASE} phase before the gripper closed: no pre-contact "
            "baseline to subtract (replay it with a model on the raw tactile input)"
        )
    return frames
