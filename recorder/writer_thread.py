"""The writer thread of a trial: it owns the :class:`~recorder.writer.TrialWriter`.

The MCAP writer is not thread-safe, so one thread writes; whatever publishes puts
``(topic, log_time_ns, publish_time_ns, message)`` into a bounded queue through
:meth:`TrialWriterThread.sink` (see :mod:`recorder.session` for the back-pressure rules). After a
write error the thread stops writing, asks the trial to end, and on close seals the partial
file in place (:func:`recorder.seal.seal_in_place`) with the messages written before the error.
"""

from __future__ import annotations

import errno
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from google.protobuf.message import Message

from recorder.protocol import StopSignal
from recorder.seal import SpaceReserve, seal_in_place
from recorder.writer import TrialWriter, publish_no_clobber
from schemas.errors import LogError, VtError
from schemas.metadata import TrialOutcome

WrittenHook = Callable[[str, int], None]
"""``(topic, log_time_ns)``, called on the writer thread after each message reached the writer."""


@dataclass(slots=True)
class StreamStats:
    """Per-topic counts and log-time span of what reached the writer (read by the progress
    display from another thread: plain ints and dict updates, no invariants across fields)."""

    counts: dict[str, int] = field(default_factory=dict)
    first_ns: dict[str, int] = field(default_factory=dict)
    last_ns: dict[str, int] = field(default_factory=dict)
    drops: dict[str, int] = field(default_factory=dict)

    def note(self, topic: str, log_time_ns: int) -> None:
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self.first_ns.setdefault(topic, log_time_ns)
        self.last_ns[topic] = log_time_ns

    def rate_hz(self, topic: str) -> float:
        n = self.counts.get(topic, 0)
        if n < 2:
            return 0.0
        span_ns = self.last_ns[topic] - self.first_ns[topic]
        return (n - 1) * 1e9 / span_ns if span_ns > 0 else 0.0


@dataclass(slots=True)
class _Open:
    writer: TrialWriter
    reserve: SpaceReserve


@dataclass(slots=True)
class _Close:
    outcome: TrialOutcome | None
    """None: discard (the trial never started)."""


_Item = tuple[str, int, int, Message] | _Open | _Close


class TrialWriterThread:
    """Owns the TrialWriter; everything else talks to it through the queue."""

    def __init__(
        self,
        *,
        maxsize: int,
        blocking: bool,
        flush_interval_s: float,
        stop: StopSignal,
        stats: StreamStats,
        on_written: WrittenHook | None,
        fsync: bool,
    ) -> None:
        self._fsync = fsync
        self._queue: queue.Queue[_Item] = queue.Queue(maxsize=maxsize)
        self._blocking = blocking
        self._idle_s = flush_interval_s
        self._stop = stop
        self._stats = stats
        self._on_written = on_written
        self._thread = threading.Thread(target=self._run, name="trial-writer", daemon=True)
        self._writer: TrialWriter | None = None
        self._reserve: SpaceReserve | None = None
        self._pending: list[tuple[str, int, int, Message]] = []
        self.drops: dict[str, int] = stats.drops
        self.error: VtError | None = None
        """The write error that ended the trial, if one did."""
        self._result: tuple[Path, VtError | None] | None = None
        self._crash: BaseException | None = None

    # producer side
    def sink(self, topic: str, log_time_ns: int, publish_time_ns: int, message: Message) -> None:
        item = (topic, log_time_ns, publish_time_ns, message)
        if self._blocking:
            while True:
                try:
                    self._queue.put(item, timeout=0.5)
                    return
                except queue.Full:
                    if not self._thread.is_alive():
                        break
        else:
            try:
                self._queue.put_nowait(item)
                return
            except queue.Full:
                pass
        self.drops[topic] = self.drops.get(topic, 0) + 1

    def start(self) -> None:
        self._thread.start()

    def open(self, writer: TrialWriter, reserve: SpaceReserve) -> None:
        self._put_control(_Open(writer, reserve))

    def close(self, outcome: TrialOutcome) -> tuple[Path, VtError | None]:
        """Write everything queued, close the log with ``outcome`` (its counts filled in)."""
        self._put_control(_Close(outcome))
        self._thread.join()
        if self._crash is not None:
            raise self._crash
        assert self._result is not None
        return self._result

    def discard(self) -> None:
        self._put_control(_Close(None))
        self._thread.join()

    def _put_control(self, item: _Open | _Close) -> None:
        while self._thread.is_alive():
            try:
                self._queue.put(item, timeout=0.5)
                return
            except queue.Full:
                continue

    # consumer side
    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # a defect: surfaced by close(); the partial file stays
            self._crash = exc
            self._stop.request("incomplete", f"writer thread failed: {exc!r}")
            if self._writer is not None:
                self._writer.abandon()
            if self._reserve is not None:
                self._reserve.release()

    def _loop(self) -> None:
        get = self._queue.get
        while True:
            try:
                item = get(timeout=self._idle_s)
            except queue.Empty:
                if self._writer is not None and self.error is None:
                    self._guard(self._writer.flush)
                continue
            if type(item) is tuple:
                if self._writer is None:
                    self._pending.append(item)
                else:
                    self._write(item)
            elif isinstance(item, _Open):
                self._writer = item.writer
                self._reserve = item.reserve
                for pending in self._pending:
                    self._write(pending)
                self._pending.clear()
            elif isinstance(item, _Close):
                if item.outcome is not None:
                    self._result = self._close(item.outcome)
                return

    def _write(self, item: tuple[str, int, int, Message]) -> None:
        topic, log_time_ns, publish_time_ns, message = item
        if self.error is not None:
            self.drops[topic] = self.drops.get(topic, 0) + 1
            return
        assert self._writer is not None
        ok = self._guard(
            lambda: self._writer.write(  # type: ignore[union-attr]
                topic, message, log_time_ns=log_time_ns, publish_time_ns=publish_time_ns
            )
        )
        if not ok:
            self.drops[topic] = self.drops.get(topic, 0) + 1
            return
        self._stats.note(topic, log_time_ns)
        if self._on_written is not None:
            self._on_written(topic, log_time_ns)

    def _guard(self, action: Callable[[], None]) -> bool:
        """Run a write; on a write error stop writing and ask the trial to end."""
        try:
            action()
            return True
        except VtError as exc:
            self.error = exc
            assert self._writer is not None
            self._writer.abandon()
            self._stop.request("incomplete", str(exc))
            return False

    def _close(self, outcome: TrialOutcome) -> tuple[Path, VtError | None]:
        writer, reserve = self._writer, self._reserve
        assert writer is not None and reserve is not None
        if self.error is None:
            try:
                path = writer.close(outcome)
                reserve.release()
                return path, None
            except VtError as exc:
                self.error = exc
                writer.abandon()
        reserve.release()  # the room the seal needs on a full disk
        return self._seal(writer, outcome, self.error)

    def _seal(
        self, writer: TrialWriter, outcome: TrialOutcome, error: VtError
    ) -> tuple[Path, VtError | None]:
        """After a write error: close the partial file in place with ``outcome`` (no copy: the
        disk may be full) and give it its final name; it stays partial if that fails."""
        what = _write_failure(error)
        outcome.status = "incomplete"
        outcome.reason = f"{what}; sealed with the messages written before it"
        try:
            report = seal_in_place(writer.partial, outcome, fsync=self._fsync)
        except (OSError, LogError) as exc:
            why = exc.strerror if isinstance(exc, OSError) else exc.detail
            return writer.partial, _kept_error(error, writer.partial, f"not sealed: {why}")
        try:
            publish_no_clobber(writer.partial, writer.path, fsync=self._fsync)
        except (OSError, VtError) as exc:
            return writer.partial, _kept_error(error, writer.partial, f"not renamed: {exc}")
        return writer.path, type(error)(
            f"{writer.path}: {what}; the log is sealed with the {report.messages_kept} messages "
            f"written before it (status incomplete)"
        )


def _write_failure(error: VtError) -> str:
    """'disk full' or 'write failed (reason)', from the OSError behind a writer's error."""
    cause = error.__cause__ or error.__context__
    if isinstance(cause, OSError):
        if cause.errno == errno.ENOSPC:
            return "disk full"
        return f"write failed ({cause.strerror or cause})"
    return str(error)


def _kept_error(error: VtError, partial: Path, why: str) -> VtError:
    return type(error)(
        f"{error}; the partial log {partial} is kept ({why}); vt-recover rebuilds it once "
        f"the disk has room"
    )
