"""The trial-event vocabulary and the stable part of a grasp, defined once for every package.

A :class:`schemas.messages.TrialEvent` on ``/trial/events`` has a kind; :data:`EVENT_KINDS`
names each. What the names mean to the rest of the project:

- ``phase``: a protocol phase begins (``TrialEvent.phase`` is one of
  :data:`schemas.topics.PHASES`);
- ``slip``, ``deformation`` (:data:`FLAG_KINDS`): the cup slipped in the fingers or the
  container deformed; the labeler flags (or leaves out) the pairs near one, the views show them
  as warnings;
- ``fault``, ``interrupted`` (:data:`ABORT_KINDS`): the trial stopped early; either ends the
  stable part, the views show them as errors;
- ``annotation``: free text (also what an unknown kind is taken for).

The stable part of a grasp (docs/dataset.md, "Filters") is where labels and the replay's
ground-truth scores come from: :func:`stable_window` opens :data:`SETTLE_NS` (vt-label's
``--settle-s`` default) after the first ``hold`` or ``fill`` phase event and closes at the first
``release`` / ``done`` phase event after that, or at a fault or interrupted event, whichever
comes first; a log that ends inside the window (truncated, interrupted without an event) keeps
it open to its end. Inside the window only times whose current phase is ``hold`` or ``fill``
(:data:`STABLE_PHASES`) count as stable (:func:`stable_mask`).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np

from schemas.vt_liquid_pb2 import TrialEvent

PHASE: Final = "phase"
ANNOTATION: Final = "annotation"
#: Events that flag the pairs near them (a disturbed grasp).
FLAG_KINDS: Final = ("slip", "deformation")
#: Events that stop a trial early and end its stable part.
ABORT_KINDS: Final = ("fault", "interrupted")

#: The name of each TrialEvent kind: its enum name in lower case.
EVENT_KINDS: Final[dict[int, str]] = {
    TrialEvent.Kind.Value(name.upper()): name
    for name in (PHASE, ANNOTATION, *FLAG_KINDS, *ABORT_KINDS)
}

#: Phases whose frames may be stable: the cup is held still (hold) or filled (fill).
STABLE_PHASES: Final = ("hold", "fill")
#: Phases that end the stable part: the gripper lets go.
END_PHASES: Final = ("release", "done")

SETTLE_S: Final = 0.5
"""Seconds after the first hold/fill phase event before the grasp counts as settled (the
gripper's force and the liquid's slosh have died down)."""
SETTLE_NS: Final = round(SETTLE_S * 1e9)


def kind_name(kind: int) -> str:
    """The name of a TrialEvent kind; an unknown kind is an annotation."""
    return EVENT_KINDS.get(kind, ANNOTATION)


@dataclass(frozen=True, slots=True)
class EventMark:
    """A trial event reduced to what the stable-part and flag rules need."""

    log_time_ns: int
    kind: str
    """One of the names in :data:`EVENT_KINDS`."""
    phase: str = ""

    @classmethod
    def of(cls, log_time_ns: int, event: TrialEvent) -> EventMark:
        return cls(log_time_ns, kind_name(event.kind), event.phase)


def phase_events(events: Iterable[EventMark]) -> list[tuple[int, str]]:
    """``(log_time_ns, phase)`` of the phase events, in the given order."""
    return [(e.log_time_ns, e.phase) for e in events if e.kind == PHASE]


@dataclass(frozen=True, slots=True)
class Window:
    """Half-open ``[start_ns, end_ns)`` of log time; ``end_ns`` None: open to the log's end."""

    start_ns: int
    end_ns: int | None

    def contains(self, time_ns: np.ndarray) -> np.ndarray:
        inside = np.asarray(time_ns) >= self.start_ns
        if self.end_ns is not None:
            inside &= np.asarray(time_ns) < self.end_ns
        return np.asarray(inside, dtype=bool)


def stable_window(events: Sequence[EventMark], *, settle_ns: int = SETTLE_NS) -> Window | None:
    """The stable window of a trial, or None when it never reached hold or fill."""
    ordered = sorted(events, key=lambda e: e.log_time_ns)
    hold_ns = next(
        (e.log_time_ns for e in ordered if e.kind == PHASE and e.phase in STABLE_PHASES), None
    )
    if hold_ns is None:
        return None
    end_ns = next(
        (
            e.log_time_ns
            for e in ordered
            if e.log_time_ns >= hold_ns
            and ((e.kind == PHASE and e.phase in END_PHASES) or e.kind in ABORT_KINDS)
        ),
        None,
    )
    return Window(hold_ns + settle_ns, end_ns)


def stable_mask(window: Window | None, time_ns: np.ndarray, phases: np.ndarray) -> np.ndarray:
    """True for the times inside ``window`` whose current phase (``phases``, one per time) is
    a stable phase; all False without a window."""
    time_ns = np.asarray(time_ns, dtype=np.int64)
    if window is None:
        return np.zeros(time_ns.shape, dtype=bool)
    in_phase = np.isin(np.asarray(phases, dtype=object), STABLE_PHASES)
    return np.asarray(window.contains(time_ns) & in_phase, dtype=bool)
