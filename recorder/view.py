"""What a trial looks like in Rerun: one view for the live recording and for the replay.

``vt-record --rerun`` (:mod:`recorder.live`) and ``vt-replay`` (:mod:`replay.views`) build on
:class:`TrialView`: the application id :data:`APPLICATION_ID`, the entity paths below, the
:data:`TIMELINE` timeline, :func:`default_blueprint` and the logging of the raw topics
(:meth:`TrialView.raw`). The replay adds its estimates, decisions and intervals on top.

Entities of the raw topics:

=================================  ============================================================
``/camera/image``                  the camera frames (JPEG, ``EncodedImage``)
``/tactile/bx``, ``/by``, ``/bz``  Bx, By and Bz of the nine taxels, one trace per taxel (uT)
``/tactile/skin``                  the 3x3 skin as a picture: each taxel's |B - B0| (below)
``/volume/ground_truth``           the log's ground truth (ml)
``/volume/estimate_logged``        estimates in the log (a closed-loop fill's, live)
``/volume/filtered_logged``        their filtered volume, when the logging filter ran (ml)
``/estimator/class_probs_logged``  their class probabilities, a bar chart over the 10 ml bins
``/volume/events``                 trial events as markers on the volume plot
``/commands/pump_logged``          what the pump did (1 on, 0 off)
``/commands/grip_force_logged``    grip-force commands sent to the gripper (N)
``/gripper/force_n``               the gripper's measured force (N)
``/gripper/opening_mm``            the opening between the fingers (mm)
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
dark background: white ground truth, bright saturated series, nine distinct taxel colours
(:data:`TAXEL_COLORS`) named "taxel 0".."taxel 8" (taxel ``k = 3 * row + col``). The pump and
grip-force series are drawn as steps (``StepAfter``: a value holds until the next one), since
they are states, not samples of a smooth signal.

The skin picture is the 3x3 grid in the fingertip's layout (row 0 on top), each pixel the
magnitude of the change of that taxel's field since the view's first tactile frame,
``|B - B0|`` in uT, on a black-red-yellow-white ramp whose full scale is the largest change seen
so far (at least :data:`SKIN_MIN_SCALE_UT`): contact lights the pressed taxels up.

Visualisation must never take the host program down: every Rerun call goes through
:meth:`TrialView._guard`, which turns an exception into :meth:`TrialView._failed` (a
:class:`ViewWarning`, and no further logging) unless ``strict`` is set, when it raises (tests
run strict).
"""

from __future__ import annotations

import math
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
from schemas.tactile import BX, BY, BZ, COLS, N_TAXELS, ROWS

APPLICATION_ID = "vt-liquid"
TIMELINE = "trial_time"
TAXEL_NAMES = tuple(f"taxel {k}" for k in range(N_TAXELS))
TAXEL_COLORS: tuple[tuple[int, int, int], ...] = (
    (240, 80, 90),
    (80, 200, 90),
    (255, 225, 40),
    (90, 150, 255),
    (250, 145, 50),
    (190, 110, 255),
    (70, 215, 240),
    (245, 80, 230),
    (250, 200, 215),
)
"""Nine colours that read on the dark theme and apart from each other, one per taxel."""
SKIN_MIN_SCALE_UT = 5.0
"""The skin picture's full scale never drops below this change (uT): noise stays dark."""

CAMERA_IMAGE = "/camera/image"
TACTILE_BX = "/tactile/bx"
TACTILE_BY = "/tactile/by"
TACTILE_BZ = "/tactile/bz"
TACTILE_SKIN = "/tactile/skin"
GROUND_TRUTH = "/volume/ground_truth"
ESTIMATE_LOGGED = "/volume/estimate_logged"
FILTERED_LOGGED = "/volume/filtered_logged"
CLASS_PROBS_LOGGED = "/estimator/class_probs_logged"
CLASS_PROBS = "/estimator/class_probs"
"""The replay's own class probabilities (:mod:`replay.views`); one bar chart view shows both."""
VOLUME_EVENTS = "/volume/events"
PUMP_LOGGED = "/commands/pump_logged"
GRIP_FORCE_LOGGED = "/commands/grip_force_logged"
GRIPPER_FORCE = "/gripper/force_n"
GRIPPER_OPENING = "/gripper/opening_mm"
PUMP = "/commands/pump"
GRIP_FORCE = "/commands/grip_force"
"""The replay's pump and grasp controllers' commands (:mod:`replay.views`)."""
EVENTS = "/events"

Style = tuple[str, tuple[int, int, int], float]
"""A series' (name, colour, line width)."""

RAW_STYLES: dict[str, Style] = {
    GROUND_TRUTH: ("ground truth", (255, 255, 255), 2.5),
    ESTIMATE_LOGGED: ("logged estimate", (255, 170, 50), 1.5),
    FILTERED_LOGGED: ("logged filtered", (255, 120, 200), 2.0),
    PUMP_LOGGED: ("pump state (logged)", (230, 230, 230), 1.5),
    GRIP_FORCE_LOGGED: ("force command (logged)", (240, 230, 110), 2.0),
    GRIPPER_FORCE: ("measured force", (90, 220, 230), 1.5),
    GRIPPER_OPENING: ("opening", (150, 230, 120), 2.0),
}
STEP_SERIES = frozenset({PUMP_LOGGED, GRIP_FORCE_LOGGED, PUMP, GRIP_FORCE})
"""States drawn as steps: a value holds until the next one (no diagonal between them)."""
_EVENT_COLOR = (255, 200, 40)
_CLASS_LOGGED_COLOR = (255, 170, 50)


class ViewWarning(UserWarning):
    """A Rerun call failed; the host program goes on without (further) visualisation."""


def _series(name: str, origin: str, contents: list[str], **kw: Any) -> rrb.TimeSeriesView:
    """A plot with its legend top left, its time axis linked to every other plot's."""
    return rrb.TimeSeriesView(
        origin=origin,
        contents=contents,
        name=name,
        plot_legend=rrb.PlotLegend(corner="LeftTop", visible=True),
        axis_x=rrb.TimeAxis(link="LinkToGlobal"),
        **kw,
    )


def default_blueprint(*, estimates: bool = True) -> rrb.Blueprint:
    """Camera, skin picture and events on the left; on the right the volume on top, then the
    tactile traces (Bx, By, Bz side by side), then pump state, grip force and gripper opening,
    then (``estimates``: a replay, or a log with estimates) the class probabilities and the
    estimator's latency. The side panels and the time panel (down to its time bar) start
    collapsed: the plots get the room. The time cursor follows the newest data: a live view
    shows the present, a file opens at the trial's end with everything loaded."""
    on_off = rrb.ScalarAxis(range=(-0.05, 1.05), zoom_lock=True)
    tactile = [
        _series(f"{axis} (uT)", path, [path])
        for axis, path in (("Bx", TACTILE_BX), ("By", TACTILE_BY), ("Bz", TACTILE_BZ))
    ]
    estimator = [
        rrb.Horizontal(
            rrb.BarChartView(
                origin="/estimator",
                contents=[CLASS_PROBS, CLASS_PROBS_LOGGED],
                name="class probabilities (10 ml bins)",
            ),
            _series("estimator latency (ms)", "/estimator", ["/estimator/latency_ms"]),
        )
    ][: int(estimates)]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin="/camera", name="camera"),
                rrb.Spatial2DView(origin=TACTILE_SKIN, name="skin |B - B0| (3x3, row 0 on top)"),
                rrb.TextLogView(origin=EVENTS, name="trial events"),
                row_shares=[3, 2, 2],
            ),
            rrb.Vertical(
                _series("volume (ml)", "/volume", ["/volume/**"]),
                rrb.Horizontal(*tactile),
                rrb.Horizontal(
                    _series("pump (1 on, 0 off)", "/commands", [PUMP, PUMP_LOGGED], axis_y=on_off),
                    _series("grip force (N)", "/", [GRIP_FORCE, GRIP_FORCE_LOGGED, GRIPPER_FORCE]),
                    _series("gripper opening (mm)", "/gripper", [GRIPPER_OPENING]),
                ),
                *estimator,
                row_shares=[3, 4, 2, 2][: 3 + len(estimator)],
            ),
            column_shares=[2, 5],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TIMELINE, state="collapsed", play_state="following"),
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
        self._skin_b0: np.ndarray | None = None
        self._skin_scale_ut = SKIN_MIN_SCALE_UT
        self._states: dict[str, float] = {}
        self.class_bin_ml: float | None = None
        """Width of the estimator's volume bins (ml): the bar chart's abscissa is each bin's
        centre; None: the class index + 0.5."""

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
        for path in (TACTILE_BX, TACTILE_BY, TACTILE_BZ):
            taxels = rr.SeriesLines(names=list(TAXEL_NAMES), colors=list(TAXEL_COLORS), widths=1.5)
            rec.log(path, taxels, static=True, strict=strict)
        for path, (name, color, width) in self._styles().items():
            step = rr.components.InterpolationMode.StepAfter if path in STEP_SERIES else None
            rec.log(
                path,
                rr.SeriesLines(names=name, colors=[color], widths=width, interpolation_mode=step),
                static=True,
                strict=strict,
            )
        rec.log(
            VOLUME_EVENTS,
            rr.SeriesPoints(
                names="trial event", colors=[_EVENT_COLOR], markers="diamond", marker_sizes=6
            ),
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
        self._buffer(TACTILE_BY, time_ns, flux[list(BY)])
        self._buffer(TACTILE_BZ, time_ns, flux[list(BZ)])
        if flux.shape == (3 * N_TAXELS,):
            self._buffer(TACTILE_SKIN, time_ns, self._skin_picture(flux))

    def _skin_picture(self, flux: np.ndarray) -> bytes:
        """The 3x3 RGB picture of ``|B - B0|`` per taxel (see the module docstring)."""
        vectors = flux.reshape(N_TAXELS, 3)
        if self._skin_b0 is None:
            self._skin_b0 = vectors.copy()
        change = np.linalg.norm(vectors - self._skin_b0, axis=1)
        finite = change[np.isfinite(change)]
        if finite.size:
            self._skin_scale_ut = max(self._skin_scale_ut, float(finite.max()))
        return skin_rgb(np.nan_to_num(change) / self._skin_scale_ut).tobytes()

    def class_probabilities(self, path: str, time_ns: int, probs: Any) -> None:
        """One step's class probabilities (a bar chart; nothing when there are none)."""
        values = np.asarray(probs, dtype=np.float64)
        if values.size:
            self._buffer(path, time_ns, values)

    def scalar(self, path: str, time_ns: int, value: float) -> None:
        """One sample of a single-valued series (``/volume/...``, ``/commands/...``)."""
        if path in STEP_SERIES:
            self._states[path] = float(value)
        self._buffer(path, time_ns, float(value))

    def hold_states(self, time_ns: int) -> None:
        """Repeat each state's (:data:`STEP_SERIES`) last value at ``time_ns`` (the trial's
        end): its step then reaches the end of the plot instead of stopping at its last
        change."""
        for path, value in self._states.items():
            last = self._columns.get(path)
            if last is None or not last.times_ns or last.times_ns[-1] < time_ns:
                self._buffer(path, time_ns, value)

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
            self.scalar(GRIPPER_OPENING, time_ns, msg.position_m * 1e3)
        elif topic == T.ESTIMATE:
            self.scalar(ESTIMATE_LOGGED, time_ns, msg.volume_ml)
            if math.isfinite(msg.filtered_volume_ml):
                self.scalar(FILTERED_LOGGED, time_ns, msg.filtered_volume_ml)
            self.class_probabilities(CLASS_PROBS_LOGGED, time_ns, list(msg.class_probabilities))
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
        if path in (CLASS_PROBS, CLASS_PROBS_LOGGED):
            self._send_bars(path, times_ns, values)
            return
        if path == CAMERA_IMAGE:
            columns: Any = rr.EncodedImage.columns(
                blob=values, media_type=["image/jpeg"] * len(values)
            )
        elif path == TACTILE_SKIN:
            columns = rr.Image.columns(buffer=values, format=[_SKIN_FORMAT] * len(values))
        else:
            columns = rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64))
        rec.send_columns(path, indexes=index, columns=columns, strict=self.strict)

    def _send_bars(self, path: str, times_ns: np.ndarray, values: list[Any]) -> None:
        """Bar charts one row at a time: ``BarChart.columns`` takes no batch of vectors. The
        logged bars are half as wide as the replay's and drawn on them: both stay visible."""
        rec = self.rec
        assert rec is not None
        logged = path == CLASS_PROBS_LOGGED
        color = _CLASS_LOGGED_COLOR if logged else _CLASS_COLOR
        step = 1.0 if self.class_bin_ml is None else self.class_bin_ml
        width = step * (0.4 if logged else 0.8)
        for t, probs in zip(self._since_origin(times_ns), values, strict=True):
            x = (np.arange(len(probs), dtype=np.float64) + 0.5) * step
            rec.set_time(TIMELINE, duration=t)
            bars = rr.BarChart(probs, abscissa=x, color=color, widths=[width] * len(probs))
            rec.log(path, bars, strict=self.strict)


_SKIN_FORMAT = rr.components.ImageFormat(
    width=COLS, height=ROWS, color_model="RGB", channel_datatype="U8"
)
_CLASS_COLOR = (90, 160, 255)
_RAMP = np.asarray([(0.0, 0, 0, 0), (0.4, 200, 30, 30), (0.75, 255, 200, 40), (1.0, 255, 255, 255)])
"""The skin picture's colour ramp: (level, r, g, b) stops, black to red to yellow to white."""


def skin_rgb(level: np.ndarray) -> np.ndarray:
    """``(ROWS, COLS, 3)`` uint8 colours of nine levels in [0, 1] (taxel order, row-major)."""
    x = np.clip(np.asarray(level, dtype=np.float64), 0.0, 1.0)
    rgb = np.stack([np.interp(x, _RAMP[:, 0], _RAMP[:, c]) for c in (1, 2, 3)], axis=-1)
    return rgb.round().astype(np.uint8).reshape(ROWS, COLS, 3)
