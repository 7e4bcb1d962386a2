"""Recording one trial: the rig publishes, a bounded queue carries, one writer thread writes.

:func:`record_trial` subscribes a sink to the rig, prepares the trial (``rig.begin_trial``),
opens the :class:`~recorder.writer.TrialWriter` with the trial metadata, runs the protocol, and
closes the log with an outcome that says how the trial ended.

Threads. The MCAP writer is not thread-safe, so one writer thread owns it
(:class:`recorder.writer_thread.TrialWriterThread`). Whatever publishes
(the simulated rig on the protocol's thread, a hardware rig's capture threads, a controller)
calls the sink, which only puts ``(topic, log_time_ns, publish_time_ns, message)`` into a bounded
queue. Messages must not be changed after they are published.

Back-pressure. With ``blocking=True`` (the default for the simulated rig, which loses nothing by
waiting) a full queue makes the publisher wait. With ``blocking=False`` (hardware, where a
capture thread must never stall on the disk) a full queue drops the sample and counts it per
topic; the counts go into the outcome's ``drops`` with the rig's own (bad serial frames).

Endings, each leaving a readable log with a status (``vt_liquid.outcome``):

- ``complete``: the protocol ran to ``done``.
- ``interrupted``: Ctrl-C (the :class:`~recorder.protocol.StopSignal`, or a KeyboardInterrupt);
  an ``INTERRUPTED`` event is logged and the file closed normally.
- ``incomplete``: a device vanished or failed (``DeviceError``; a ``FAULT`` event is logged), or
  the disk filled. After a write error the writer stops writing; the partial file is sealed in
  place (:func:`recorder.seal.seal_in_place`: cut after its last complete chunk, which frees the
  torn one, then the outcome and a summary, a few KiB) and renamed to its final name. If even
  that fails the partial file stays, readable up to its last complete chunk, for ``vt-recover``.

Crash safety is the writer's: chunks are closed and fsynced every ``flush_interval_s`` of wall
or log time; the writer thread also flushes when its queue has been idle that long, so a stalled
stream loses no more.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from recorder.protocol import (
    FillController,
    ProtocolConfig,
    ProtocolResult,
    StopSignal,
    TrialStopped,
    run_trial,
)
from recorder.seal import SpaceReserve, reserve_path
from recorder.writer import DEFAULT_FLUSH_INTERVAL_S, TrialWriter
from recorder.writer_thread import StreamStats, TrialWriterThread, WrittenHook
from rigs.rig import Rig, Sink, TrialSpec
from schemas.errors import VtError
from schemas.messages import TrialEvent
from schemas.metadata import MAX_VOLUME_ML, TrialMetadata, TrialOutcome
from schemas.topics import EVENTS

TrialProtocol = Callable[..., ProtocolResult]
"""Runs a prepared trial; :func:`recorder.protocol.run_trial` and anything called like it."""


@dataclass(frozen=True, slots=True)
class RecordingConfig:
    """How a trial is written."""

    flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S
    """The most data, in wall or log time, a crash may lose."""
    queue_size: int = 512
    """Samples the queue holds (about 4 s of camera, tactile and gripper at nominal rates)."""
    blocking: bool | None = None
    """Full queue: wait (True) or drop and count (False); None: wait for the simulated rig only."""
    fsync: bool = True
    max_volume_ml: float = MAX_VOLUME_ML


@dataclass(slots=True)
class TrialResult:
    """How a trial ended and where its log is."""

    path: Path
    """The final log, or the partial file when the log could not be closed (see ``error``)."""
    status: str
    outcome: TrialOutcome
    metadata: TrialMetadata
    protocol: ProtocolResult | None = None
    error: VtError | None = None
    """What ended the trial early: a device error or a write error; None otherwise."""
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status == "complete"

    def message(self) -> str:
        """One line for the terminal."""
        if self.status == "complete":
            return f"{self.metadata.trial_id}: complete -> {self.path}"
        why = str(self.error) if self.error is not None else self.outcome.reason
        where = "" if str(self.path) in why else f" (log: {self.path})"
        return f"{self.metadata.trial_id} {self.status}: {why}{where}"


def record_trial(
    rig: Rig,
    spec: TrialSpec,
    path: str | Path,
    *,
    config: RecordingConfig | None = None,
    fill_controller: FillController | None = None,
    protocol: TrialProtocol = run_trial,
    protocol_config: ProtocolConfig | None = None,
    stop: StopSignal | None = None,
    observers: Iterable[Sink] = (),
    on_written: WrittenHook | None = None,
    stats: StreamStats | None = None,
) -> TrialResult:
    """Record one trial of ``rig`` (connected) into ``path`` (which must not exist).

    ``fill_controller``: the closed-loop hook of :func:`recorder.protocol.run_trial`.
    ``protocol``: called as ``protocol(rig, spec, trial_info=..., fill_controller=..., stop=...,
    config=..., max_volume_ml=...)``. ``observers``: further sinks (a live view) subscribed for
    the trial. ``stats``: filled in as messages are written (for a progress display).

    Returns for every ending of a started trial (see the module docstring); raises before the
    trial starts: :class:`OutputExistsError` for an existing ``path`` or partial file,
    ``DeviceError`` from ``begin_trial``.
    """
    cfg = config or RecordingConfig()
    stop = stop or StopSignal()
    stats = stats if stats is not None else StreamStats()
    blocking = cfg.blocking if cfg.blocking is not None else rig.kind == "sim"
    t0 = time.monotonic()
    pipe = TrialWriterThread(
        maxsize=cfg.queue_size,
        blocking=blocking,
        flush_interval_s=cfg.flush_interval_s,
        stop=stop,
        stats=stats,
        on_written=on_written,
        fsync=cfg.fsync,
    )
    observers = list(observers)
    rig.subscribe(pipe.sink)
    for obs in observers:
        rig.subscribe(obs)
    pipe.start()
    try:
        info = rig.begin_trial(spec)
        meta = trial_metadata(rig, spec, info, max_volume_ml=cfg.max_volume_ml)
        reserve: SpaceReserve | None = None
        try:
            reserve = SpaceReserve(reserve_path(Path(path)))
            writer = TrialWriter(path, meta, flush_interval_s=cfg.flush_interval_s, fsync=cfg.fsync)
        except BaseException:
            if reserve is not None:
                reserve.release()
            with contextlib.suppress(Exception):
                rig.end_trial()
            raise
    except BaseException:
        _unsubscribe(rig, pipe.sink, observers)
        pipe.discard()
        raise
    pipe.open(writer, reserve)

    status, reason = "complete", ""
    error: VtError | None = None
    result: ProtocolResult | None = None
    try:
        result = protocol(
            rig,
            spec,
            trial_info=info,
            fill_controller=fill_controller,
            stop=stop,
            config=protocol_config,
            max_volume_ml=cfg.max_volume_ml,
        )
    except TrialStopped:
        status, reason = stop.status, stop.reason
        error = pipe.error
        if status == "interrupted":
            _event(rig, TrialEvent.INTERRUPTED, reason or "interrupted")
    except KeyboardInterrupt:
        status, reason = "interrupted", "KeyboardInterrupt"
        _event(rig, TrialEvent.INTERRUPTED, reason)
    except VtError as exc:
        status, reason, error = "incomplete", str(exc), exc
        _event(rig, TrialEvent.FAULT, reason)
    except BaseException as exc:
        # A defect, not an expected ending: keep what was recorded, then let it surface.
        _finish(rig, pipe, observers, "incomplete", f"internal error: {exc!r}")
        raise

    if status == "complete" and result is not None and result.fill_stop_reason:
        reason = result.fill_stop_reason  # the pump stopped early; the log is whole
    end_status, outcome_path, end_error = _finish(rig, pipe, observers, status, reason)
    if end_error is not None:
        error = end_error
    wall_s = time.monotonic() - t0
    return TrialResult(outcome_path, end_status.status, end_status, meta, result, error, wall_s)


_METADATA_KEYS = frozenset(
    {
        "container",
        "premeasured_volume_ml",
        "seed",
        "seeds",
        "rig_config",
        "rig_name",
        "scenario",
        "start_time_ns",
        "camera_roi_px",
    }
)


def trial_metadata(
    rig: Rig, spec: TrialSpec, info: Mapping[str, Any], *, max_volume_ml: float = MAX_VOLUME_ML
) -> TrialMetadata:
    """The ``vt_liquid.trial`` record from the spec and what ``begin_trial`` returned.

    Whatever else the rig reports for the trial (perturbations it drew, the grip force, sensor
    gains, the scale's first reading) is kept under ``rig_config["trial"]``. ``start_time_ns``
    is the rig's trial start (its clock after ``begin_trial``), ``started_at`` the real
    wall-clock time of recording. ``camera_roi_px`` comes from the rig's ``camera_roi_px``
    (the simulated rig derives it from its geometry) or, failing that, from its config's
    ``[camera] roi_px`` (hardware); None when neither gives one.
    """
    rig_config = dict(info.get("rig_config") or {})
    extra = {k: v for k, v in info.items() if k not in _METADATA_KEYS}
    if extra:
        rig_config["trial"] = _jsonable(extra)
    container = info.get("container", "")
    premeasured = info.get("premeasured_volume_ml", spec.volume_ml)
    start = info.get("start_time_ns")
    return TrialMetadata(
        trial_id=spec.trial_id,
        rig=rig.kind,
        scenario="fill" if spec.scenario == "fill" else "static",
        rig_name=str(info.get("rig_name", "")),
        container=container if isinstance(container, str) else str(container),
        premeasured_volume_ml=None if premeasured is None else float(premeasured),
        target_volume_ml=spec.target_ml,
        max_volume_ml=max_volume_ml,
        seed=int(info.get("seed", spec.seed)) if info.get("seed", spec.seed) is not None else None,
        seeds={str(k): int(v) for k, v in dict(info.get("seeds") or {}).items()},
        batch_index=spec.batch_index,
        started_at=dt.datetime.now(dt.UTC).isoformat(timespec="milliseconds"),
        start_time_ns=int(start) if start is not None else rig.clock.now_ns(),
        rig_config=rig_config,
        camera_roi_px=_camera_roi(info, rig_config),
        notes=str(spec.extra.get("notes", "")),
    )


def _camera_roi(info: Mapping[str, Any], rig_config: Mapping[str, Any]) -> list[int] | None:
    roi = info.get("camera_roi_px")
    if roi is None:
        camera = rig_config.get("camera")
        roi = camera.get("roi_px") if isinstance(camera, Mapping) else None
    return None if roi is None else [int(v) for v in roi]


def _jsonable(value: Any) -> Any:
    """Plain JSON values (NumPy scalars and arrays become numbers and lists)."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist"):
        return value.tolist()
    return value


# -- ending a trial ----------------------------------------------------------------------------


def _event(rig: Rig, kind: int, text: str) -> None:
    now = rig.clock.now_ns()
    with contextlib.suppress(Exception):
        rig.publish(EVENTS, now, now, TrialEvent(event_time_ns=now, kind=kind, text=text))  # type: ignore[arg-type]


def _unsubscribe(rig: Rig, sink: Sink, observers: list[Sink]) -> None:
    rig.unsubscribe(sink)
    for obs in observers:
        rig.unsubscribe(obs)


def _finish(
    rig: Rig,
    pipe: TrialWriterThread,
    observers: list[Sink],
    status: str,
    reason: str,
) -> tuple[TrialOutcome, Path, VtError | None]:
    """Stop the streams, drain the queue, close the log. Returns (outcome, path, error)."""
    end: Mapping[str, Any] = {}
    error: VtError | None = None
    try:
        end = rig.end_trial() or {}
    except VtError as exc:
        error = exc
        if status == "complete":
            status, reason = "incomplete", str(exc)
    finally:
        _unsubscribe(rig, pipe.sink, observers)
    drops = dict(pipe.drops)
    for stream, n in dict(end.get("drops") or {}).items():
        drops[stream] = drops.get(stream, 0) + int(n)
    final = end.get("final_measured_volume_ml")
    outcome = TrialOutcome(
        status=status,  # type: ignore[arg-type]
        reason=reason,
        final_measured_volume_ml=None if final is None else float(final),
        end_time_ns=rig.clock.now_ns(),
        drops={k: v for k, v in drops.items() if v},
        events={str(k): int(v) for k, v in dict(end.get("events") or {}).items()},
    )
    path, write_error = pipe.close(outcome)
    if write_error is not None:
        error = write_error
        if outcome.status == "complete":
            outcome.status = "incomplete"
    return outcome, path, error
