"""What a replay (or a closed-loop fill) looks like in Rerun.

Entities, all on the ``log_time`` timeline (the log's integer-nanosecond times):

=================================  ============================================================
``/camera/image``                  the camera frames (JPEG, ``EncodedImage``)
``/tactile/bx``, ``/tactile/bz``   Bx and Bz of the nine taxels, one trace per taxel (uT)
``/volume/estimate``               the single-step estimate (ml), while the cup is held
``/volume/interval_low``           the lower end of the checkpoint's interval around it (ml)
``/volume/interval_high``          its upper end (neither when the checkpoint has no interval)
``/volume/filtered``               the causal filter's output, when it runs (ml)
``/volume/ground_truth``           the log's ground truth (ml)
``/volume/target``                 the pump controller's target (ml)
``/volume/estimate_logged``        estimates already in the log (a closed-loop fill's, live)
``/volume/events``                 trial events as markers on the volume plot
``/commands/pump``                 the pump controller's command (1 on, 0 off) during the fill
``/commands/pump_logged``          what the logged pump did
``/commands/grip_force``           the grasp controller's grip-force command (N)
``/commands/grip_force_logged``    grip-force commands in the log (N)
``/estimator/latency_ms``          preprocessing + inference time per step
``/events``                        trial events as text
=================================  ============================================================

Each stream has its own small ``_send_*`` method; the traces go out as columns
(``rr.send_columns``), buffered and flushed every ``flush_every_ns`` of log time, not one call per
sample. The default blueprint is built up front and sent with the sink. The colours are chosen
for the viewer's dark background: light ground truth, saturated but bright series.

Visualisation must never take the host program down: every Rerun call goes through
:meth:`ReplayView._guard`, which turns an exception into a :class:`ViewWarning` (and stops
logging) unless ``strict`` is set, when it raises (tests run strict).
"""

from __future__ import annotations

import os
import uuid
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from schemas.errors import OutputExistsError
from schemas.tactile import BX, BZ, N_TAXELS

# Not "log_time": the SDK fills a timeline of that name with the wall clock of each call.
# (A space in the name leaves the .rrd without its manifest: `rerun rrd verify` fails.)
TIMELINE = "trial_time"
APPLICATION_ID = "vt-liquid"
TAXEL_NAMES = tuple(f"taxel {k}" for k in range(N_TAXELS))
_EVENT_COLOR = (240, 180, 40)
_ESTIMATE_COLOR = (80, 160, 255)
_INTERVAL_COLOR = (150, 200, 255)
"""A lighter tint of the estimate's blue: the interval reads as belonging to it."""


class ViewWarning(UserWarning):
    """A Rerun call failed; the replay goes on without (further) visualisation."""


def default_blueprint() -> rrb.Blueprint:
    """Camera and events on the left; volume, tactile traces and commands on the right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin="/camera", name="camera"),
                rrb.TextLogView(origin="/events", name="trial events"),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/volume", name="volume (ml)"),
                rrb.TimeSeriesView(origin="/tactile/bx", name="Bx (uT)"),
                rrb.TimeSeriesView(origin="/tactile/bz", name="Bz (uT)"),
                rrb.TimeSeriesView(
                    origin="/commands",
                    contents=["/commands/pump", "/commands/pump_logged"],
                    name="pump command",
                ),
                rrb.TimeSeriesView(
                    origin="/commands",
                    contents=["/commands/grip_force", "/commands/grip_force_logged"],
                    name="grip force command (N)",
                ),
                rrb.TimeSeriesView(origin="/estimator", name="estimator latency (ms)"),
                row_shares=[3, 2, 2, 1, 1, 1],
            ),
            column_shares=[2, 3],
        ),
        rrb.TimePanel(timeline=TIMELINE),
        collapse_panels=False,
    )


@dataclass(slots=True)
class _Column:
    """Buffered rows of one entity: times and values (scalars or per-row vectors)."""

    times_ns: list[int] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)

    def add(self, time_ns: int, value: Any) -> None:
        self.times_ns.append(time_ns)
        self.values.append(value)

    def take(self) -> tuple[np.ndarray, list[Any]]:
        times = np.asarray(self.times_ns, dtype=np.int64).astype("datetime64[ns]")
        values = self.values
        self.times_ns, self.values = [], []
        return times, values


@dataclass(frozen=True, slots=True)
class ViewTarget:
    """Where the view goes: an .rrd file, a spawned viewer, or a gRPC + web server."""

    rrd: Path | None = None
    spawn: bool = False
    serve: bool = False
    memory: bool = False
    """Keep the recording in memory (tests, benchmarks)."""

    @property
    def enabled(self) -> bool:
        return self.rrd is not None or self.spawn or self.serve or self.memory


class ReplayView:
    """One Rerun recording of one trial (replayed or live). Use as a context manager."""

    def __init__(
        self,
        target: ViewTarget,
        *,
        recording_name: str,
        strict: bool = False,
        flush_every_ns: int = 2_000_000_000,
        recording_id: str | None = None,
    ) -> None:
        self.target = target
        self.strict = strict
        self.flush_every_ns = flush_every_ns
        self.server_url: str | None = None
        self._ok = target.enabled
        self._columns: dict[str, _Column] = {}
        self._last_flush_ns: int | None = None
        self._partial: Path | None = None
        self.memory: rr.MemoryRecording | None = None
        self.rec: rr.RecordingStream | None = None
        if target.rrd is not None and target.rrd.exists():
            raise OutputExistsError(target.rrd, "pass another --rerun path")
        if not self._ok:
            return
        rid = recording_id or uuid.uuid4().hex
        with self._guard("open the recording"):
            self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=rid)
            self.rec.send_recording_name(recording_name)
            blueprint = default_blueprint()
            if target.rrd is not None:
                self._partial = target.rrd.with_name(f".{target.rrd.name}.partial")
                self._partial.unlink(missing_ok=True)
                self.rec.save(self._partial, default_blueprint=blueprint)
            elif target.spawn:
                self.rec.spawn(default_blueprint=blueprint)
            elif target.serve:
                self.server_url = self.rec.serve_grpc(default_blueprint=blueprint)
                rr.serve_web_viewer(connect_to=self.server_url, open_browser=False)
            else:
                self.memory = self.rec.memory_recording()
                self.rec.send_blueprint(blueprint)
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
            warnings.warn(
                f"Rerun: could not {what} ({type(exc).__name__}: {exc}); "
                "continuing without visualisation",
                ViewWarning,
                stacklevel=3,
            )

    @property
    def active(self) -> bool:
        return self._ok and self.rec is not None

    def _call(self, what: str, fn: Callable[[], object]) -> None:
        if not self.active:
            return
        with self._guard(what):
            fn()

    # -- static parts ------------------------------------------------------------------------

    def _send_static(self) -> None:
        rec = self.rec
        assert rec is not None
        strict = self.strict
        rec.log("/tactile/bx", rr.SeriesLines(names=list(TAXEL_NAMES)), static=True, strict=strict)
        rec.log("/tactile/bz", rr.SeriesLines(names=list(TAXEL_NAMES)), static=True, strict=strict)
        styles = {
            "/volume/estimate": ("estimate", _ESTIMATE_COLOR, 2.0),
            "/volume/interval_low": ("interval, low", _INTERVAL_COLOR, 1.0),
            "/volume/interval_high": ("interval, high", _INTERVAL_COLOR, 1.0),
            "/volume/filtered": ("filtered", (80, 220, 130), 2.5),
            "/volume/ground_truth": ("ground truth", (235, 235, 235), 1.5),
            "/volume/target": ("target", (250, 90, 90), 1.0),
            "/volume/estimate_logged": ("logged estimate", (250, 170, 60), 1.0),
            "/commands/pump": ("pump command", (250, 90, 90), 2.0),
            "/commands/pump_logged": ("logged pump", (175, 175, 175), 1.0),
            "/commands/grip_force": ("grasp controller", (200, 140, 250), 2.0),
            "/estimator/latency_ms": ("latency", (175, 175, 175), 1.0),
        }
        for path, (name, color, width) in styles.items():
            rec.log(
                path,
                rr.SeriesLines(names=name, colors=[color], widths=width),
                static=True,
                strict=strict,
            )
        rec.log(
            "/commands/grip_force_logged",
            rr.SeriesPoints(
                names="logged command", colors=[(230, 230, 120)], markers="diamond", marker_sizes=4
            ),
            static=True,
            strict=strict,
        )
        rec.log(
            "/volume/events",
            rr.SeriesPoints(
                names="trial event", colors=[_EVENT_COLOR], markers="diamond", marker_sizes=6
            ),
            static=True,
            strict=strict,
        )

    # -- buffered streams -------------------------------------------------------------------

    def _buffer(self, path: str, time_ns: int, value: Any) -> None:
        if not self.active:
            return
        self._columns.setdefault(path, _Column()).add(time_ns, value)
        if self._last_flush_ns is None:
            self._last_flush_ns = time_ns
        elif time_ns - self._last_flush_ns >= self.flush_every_ns:
            self.flush_columns()
            self._last_flush_ns = time_ns

    def camera(self, time_ns: int, jpeg: bytes) -> None:
        self._buffer("/camera/image", time_ns, jpeg)

    def tactile(self, time_ns: int, flux_ut: np.ndarray) -> None:
        flux = np.asarray(flux_ut, dtype=np.float64)
        self._buffer("/tactile/bx", time_ns, flux[list(BX)])
        self._buffer("/tactile/bz", time_ns, flux[list(BZ)])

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
        rec.set_time(TIMELINE, timestamp=np.datetime64(time_ns, "ns"))
        rec.log("/events", rr.TextLog(text, level=level), strict=self.strict)
        rec.log("/volume/events", rr.Scalars(at_ml), strict=self.strict)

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

    def _send(self, path: str, times: np.ndarray, values: list[Any]) -> None:
        rec = self.rec
        assert rec is not None
        index = [rr.TimeColumn(TIMELINE, timestamp=times)]
        if path == "/camera/image":
            columns: Any = rr.EncodedImage.columns(
                blob=values, media_type=["image/jpeg"] * len(values)
            )
        else:
            columns = rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64))
        rec.send_columns(path, indexes=index, columns=columns, strict=self.strict)

    # -- lifecycle ---------------------------------------------------------------------------

    def close(self) -> Path | None:
        """Flush, finish the sink; an .rrd is moved to its final name (never over a file)."""
        self.flush_columns()
        if self.rec is None:
            return None
        rec = self.rec
        with self._guard("finish the recording"):
            rec.flush()
            if self._partial is not None:
                rec.disconnect()
        final = self.target.rrd
        if self._partial is None or final is None or not self._partial.exists():
            return None
        try:
            os.link(self._partial, final)
        except FileExistsError:
            raise OutputExistsError(final, f"the recording is kept at {self._partial}") from None
        except OSError:  # a file system without hard links
            if final.exists():
                raise OutputExistsError(
                    final, f"the recording is kept at {self._partial}"
                ) from None
            os.replace(self._partial, final)
            return final
        self._partial.unlink()
        return final

    def discard(self) -> None:
        """Stop without publishing: a partial .rrd is removed."""
        if self.rec is not None:
            with self._guard("close the recording"):
                self.rec.disconnect()
        self._ok = False
        if self._partial is not None:
            self._partial.unlink(missing_ok=True)

    def __enter__(self) -> ReplayView:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.discard()
