"""What a trial looks like in Rerun: one view for the live recording and for the replay.

``vt-record --rerun`` (:mod:`recorder.live`) and ``vt-replay`` (:mod:`replay.views`) build on
:class:`TrialView`: the application id :data:`APPLICATION_ID`, the entity paths below, the
:data:`TIMELINE` timeline, :func:`default_blueprint` and the logging of the raw topics
(:meth:`TrialView.raw`). The replay adds its estimates, decisions and intervals on top.

Entities of the raw topics:

=================================  ============================================================
``/camera/image``                  the camera frames (JPEG, ``EncodedImage``)
``/tactile/bx``, ``/tactile/bz``   Bx and Bz of the nine taxels, one trace per taxel (uT)
``/volume/ground_truth``           the log's ground truth (ml)
``/volume/estimate_logged``        estimates in the log (a closed-loop fill's, live)
``/volume/events``                 trial events as markers on the volume plot
``/commands/pump_logged``          what the pump did (1 on, 0 off)
``/commands/grip_force_logged``    grip-force commands sent to the gripper (N)
``/gripper/force_n``               the gripper's measured force (N)
``/events``                        trial events as text (slips, deformations as warnings)
=================================  ============================================================

Time: every entity is on the ``trial_time`` timeline, a duration in seconds from the trial's
start (:attr:`TrialView.origin_ns`, by default the log time of the first sample the view is
given). A batch's live view keeps the first trial's origin, so its later trials follow on the
same timeline. The SDK's own ``log_time`` timeline (the wall clock of each call) is switched
off (:func:`open_stream`): it would sort samples by when the viewer got them, not by when the
rig measured them. (A space in the timeline's name leaves the .rrd without its manifest:
``rerun rrd verify`` fails.)

The traces go out as columns (``rr.send_columns``), buffered and flushed every
``flush_every_ns`` of log time, not one call per sample. The colours are chosen for the viewer's
dark background: light ground truth, saturated but bright series.

Visualisation must never take the host program down: every Rerun call goes through
:meth:`TrialView._guard`, which turns an exception into :meth:`TrialView._failed` (a
:class:`ViewWarning`, and no further logging) unless ``strict`` is set, when it raises (tests
run strict).
"""

from __future__ import annotations

import uuid
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from schemas import events as E
from schemas import topics as T
from schemas.messages import TrialEvent
from schemas.tactile import BX, BZ, N_TAXELS

APPLICATION_ID = "vt-liquid"
TIMELINE = "trial_time"
TAXEL_NAMES = tuple(f"taxel {k}" for k in range(N_TAXELS))

CAMERA_IMAGE = "/camera/image"
TACTILE_BX = "/tactile/bx"
TACTILE_BZ = "/tactile/bz"
GROUND_TRUTH = "/volume/ground_truth"
ESTIMATE_LOGGED = "/volume/estimate_logged"
VOLUME_EVENTS = "/volume/events"
PUMP_LOGGED = "/commands/pump_logged"
GRIP_FORCE_LOGGED = "/commands/grip_force_logged"
GRIPPER_FORCE = "/gripper/force_n"
EVENTS = "/events"

Style = tuple[str, tuple[int, int, int], float]
"""A series' (name, colour, line width)."""

RAW_STYLES: dict[str, Style] = {
    GROUND_TRUTH: ("ground truth", (235, 235, 235), 1.5),
    ESTIMATE_LOGGED: ("logged estimate", (250, 170, 60), 1.0),
    PUMP_LOGGED: ("logged pump", (175, 175, 175), 1.0),
    GRIPPER_FORCE: ("measured force", (120, 200, 200), 1.0),
}
_EVENT_COLOR = (240, 180, 40)


class ViewWarning(UserWarning):
    """A Rerun call failed; the host program goes on without (further) visualisation."""


def default_blueprint() -> rrb.Blueprint:
    """Camera and events on the left; volume, tactile traces and commands on the right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin="/camera", name="camera"),
                rrb.TextLogView(origin=EVENTS, name="trial events"),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/volume", name="volume (ml)"),
                rrb.TimeSeriesView(origin=TACTILE_BX, name="Bx (uT)"),
                rrb.TimeSeriesView(origin=TACTILE_BZ, name="Bz (uT)"),
                rrb.TimeSeriesView(
                    origin="/commands",
                    contents=["/commands/pump", PUMP_LOGGED],
                    name="pump command",
                ),
                rrb.TimeSeriesView(
                    origin="/",
                    contents=["/commands/grip_force", GRIP_FORCE_LOGGED, GRIPPER_FORCE],
                    name="grip force (N)",
                ),
                rrb.TimeSeriesView(origin="/estimator", name="estimator latency (ms)"),
                row_shares=[3, 2, 2, 1, 1, 1],
            ),
            column_shares=[2, 3],
        ),
        rrb.TimePanel(timeline=TIMELINE),
        collapse_panels=False,
    )


def event_text(msg: TrialEvent) -> tuple[str, str]:
    """(text, Rerun level) of a trial event: flags warn, an early stop is an error."""
    if msg.kind == TrialEvent.PHASE:
        return f"phase {msg.phase}", "INFO"
    kind = E.EVENT_KINDS.get(msg.kind, "event")
    text = f"{kind}: {msg.text}" if msg.text else kind
    level = "WARN" if kind in E.FLAG_KINDS else "ERROR" if kind in E.ABORT_KINDS else "INFO"
    return text, level


def open_stream(recording_name: str, *, recording_id: str | None = None) -> rr.RecordingStream:
    """A recording of :data:`APPLICATION_ID` without the SDK's wall-clock ``log_time``."""
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id or uuid.uuid4().hex)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    rec.send_recording_name(recording_name)
    return rec


@dataclass(slots=True)
class _Column:
    """Buffered rows of one entity: times and values (scalars or per-row vectors)."""

    times_ns: list[int] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)

    def add(self, time_ns: int, value: Any) -> None:
        self.times_ns.append(time_ns)
        self.values.append(value)

    def take(self) -> tuple[np.ndarray, list[Any]]:
        times = np.asarray(self.times_ns, dtype=np.int64)
        values = self.values
        self.times_ns, self.values = [], []
        return times, values


class TrialView:
    """One Rerun recording of trials. Its owner opens the stream (:func:`open_stream`, a sink
    with :func:`default_blueprint`) and calls :meth:`attach`."""

    def __init__(
        self,
        *,
        strict: bool = False,
        flush_every_ns: int = 2_000_000_000,
        on_failure: Callable[[str], None] | None = None,
    ) -> None:
        self.strict = strict
        self._on_failure = on_failure
        self.flush_every_ns = flush_every_ns
        self.origin_ns: int | None = None
        """Log time of ``trial_time`` 0 (None: the first sample's)."""
        self.rec: rr.RecordingStream | None = None
        self._ok = True
        self._columns: dict[str, _Column] = {}
        self._last_flush_ns: int | None = None
        self._volume_ml = 0.0

    def attach(self, rec: rr.RecordingStream) -> None:
        self.rec = rec
        with self._guard("set up the view"):
            self._send_static()

    # -- safety -----------------------------------------------------------------------------

    @contextmanager
    def _guard(self, what: str) -> Iterator[None]:
        try:
            yield
        except Exception as exc:
            if self.strict:
                raise
            self._ok = False
            self._failed(what, exc)

    def _failed(self, what: str, exc: Exception) -> None:
        """Report a failed Rerun call (once: the view is inactive from then on): to
        ``on_failure`` when given, else as a :class:`ViewWarning`."""
        text = f"Rerun: could not {what} ({type(exc).__name__}: {exc})"
        if self._on_failure is not None:
            self._on_failure(text)
            return
        warnings.warn(f"{text}; continuing without visualisation", ViewWarning, stacklevel=4)

    @property
    def active(self) -> bool:
        return self._ok and self.rec is not None

    def _call(self, what: str, fn: Callable[[], object]) -> None:
        if not self.active:
            return
        with self._guard(what):
            fn()

    # -- static parts ------------------------------------------------------------------------

    def _styles(self) -> dict[str, Style]:
        """The series' names and colours; a subclass adds its own."""
        return dict(RAW_STYLES)

    def _send_static(self) -> None:
        rec = self.rec
        assert rec is not None
        strict = self.strict
        for path in (TACTILE_BX, TACTILE_BZ):
            rec.log(path, rr.SeriesLines(names=list(TAXEL_NAMES)), static=True, strict=strict)
        for path, (name, color, width) in self._styles().items():
            rec.log(
                path,
                rr.SeriesLines(names=name, colors=[color], widths=width),
                static=True,
                strict=strict,
            )
        points = {
            GRIP_FORCE_LOGGED: ("logged command", (230, 230, 120), 4),
            VOLUME_EVENTS: ("trial event", _EVENT_COLOR, 6),
        }
        for path, (name, color, size) in points.items():
            rec.log(
                path,
                rr.SeriesPoints(names=name, colors=[color], markers="diamond", marker_sizes=size),
                static=True,
                strict=strict,
            )

    # -- time --------------------------------------------------------------------------------

    def set_origin(self, origin_ns: int) -> None:
        """Put ``trial_time`` 0 at this log time (the trial's start)."""
        self.origin_ns = origin_ns

    def _since_origin(self, times_ns: np.ndarray) -> np.ndarray:
        if self.origin_ns is None:
            self.origin_ns = int(times_ns[0]) if times_ns.size else 0
        return (np.asarray(times_ns, dtype=np.int64) - self.origin_ns).astype("timedelta64[ns]")

    # -- buffered streams -------------------------------------------------------------------

    def _buffer(self, path: str, time_ns: int, value: Any) -> None:
        if not self.active:
            return
        if self.origin_ns is None:
            self.origin_ns = time_ns
        self._columns.setdefault(path, _Column()).add(time_ns, value)
        if self._last_flush_ns is None:
            self._last_flush_ns = time_ns
        elif time_ns - self._last_flush_ns >= self.flush_every_ns:
            self.flush_columns()
            self._last_flush_ns = time_ns

    def camera(self, time_ns: int, jpeg: bytes) -> None:
        self._buffer(CAMERA_IMAGE, time_ns, jpeg)

    def tactile(self, time_ns: int, flux_ut: np.ndarray) -> None:
        flux = np.asarray(flux_ut, dtype=np.float64)
        self._buffer(TACTILE_BX, time_ns, flux[list(BX)])
        self._buffer(TACTILE_BZ, time_ns, flux[list(BZ)])

    def scalar(self, path: str, time_ns: int, value: float) -> None:
        """One sample of a single-valued series (``/volume/...``, ``/commands/...``)."""
        self._buffer(path, time_ns, float(value))

    def event(self, time_ns: int, text: str, *, level: str = "INFO", at_ml: float = 0.0) -> None:
        """A trial event: a text line and a marker on the volume plot at ``at_ml``."""
        if not self.active:
            return
        rec = self.rec
        assert rec is not None
        self._call("log an event", lambda: self._send_event(rec, time_ns, text, level, at_ml))

    def _send_event(
        self, rec: rr.RecordingStream, time_ns: int, text: str, level: str, at_ml: float
    ) -> None:
        rec.set_time(TIMELINE, duration=self._since_origin(np.asarray([time_ns]))[0])
        rec.log(EVENTS, rr.TextLog(text, level=level), strict=self.strict)
        rec.log(VOLUME_EVENTS, rr.Scalars(at_ml), strict=self.strict)

    def raw(self, topic: str, time_ns: int, msg: Any, *, at_ml: float | None = None) -> None:
        """One logged message of a raw topic; an event's marker sits at ``at_ml`` (default:
        the newest ground truth). Other topics are not shown."""
        if topic == T.CAMERA:
            self.camera(time_ns, bytes(msg.data))
        elif topic == T.TACTILE:
            self.tactile(time_ns, np.asarray(msg.flux_ut))
        elif topic == T.GROUND_TRUTH:
            self._volume_ml = msg.volume_ml
            self.scalar(GROUND_TRUTH, time_ns, msg.volume_ml)
        elif topic == T.PUMP_STATE:
            self.scalar(PUMP_LOGGED, time_ns, 1.0 if msg.on else 0.0)
        elif topic == T.GRIPPER_COMMAND:
            self.scalar(GRIP_FORCE_LOGGED, time_ns, msg.force_n)
        elif topic == T.GRIPPER_STATE:
            self.scalar(GRIPPER_FORCE, time_ns, msg.force_n)
        elif topic == T.ESTIMATE:
            self.scalar(ESTIMATE_LOGGED, time_ns, msg.volume_ml)
        elif topic == T.EVENTS:
            text, level = event_text(msg)
            self.event(
                time_ns, text, level=level, at_ml=self._volume_ml if at_ml is None else at_ml
            )

    def flush_columns(self) -> None:
        """Send every buffered column."""
        if not self.active:
            return
        for path, column in self._columns.items():
            if column.times_ns:
                times, values = column.take()
                with self._guard(f"send {path}"):
                    self._send(path, times, values)
                if not self.active:
                    return

    def _send(self, path: str, times_ns: np.ndarray, values: list[Any]) -> None:
        rec = self.rec
        assert rec is not None
        index = [rr.TimeColumn(TIMELINE, duration=self._since_origin(times_ns))]
        if path == CAMERA_IMAGE:
            columns: Any = rr.EncodedImage.columns(
                blob=values, media_type=["image/jpeg"] * len(values)
            )
        else:
            columns = rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64))
        rec.send_columns(path, indexes=index, columns=columns, strict=self.strict)
