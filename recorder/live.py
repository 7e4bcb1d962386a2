"""The optional live view of a recording in Rerun (``vt-record --rerun``).

It is the trial view of :mod:`recorder.view` (the same application id, entities, ``trial_time``
timeline and blueprint as ``vt-replay``'s, without the estimator's panels: a recording has no
estimates), fed with the raw topics as the rig publishes them.

It can never slow or crash the recording: its sink only offers each sample to a bounded queue
and drops it (counted) when the queue is full; one worker thread logs to Rerun; any error in
Rerun (no viewer, a closed connection, a bad frame) disables the view with one warning on
stderr and the recording goes on. Rerun logging costs ~70 us per image and ~40 us per scalar
row (docs/benchmarks.md), so the worker also skips camera frames when it falls behind, and the
traces go out as columns every :data:`FLUSH_EVERY_NS` of log time.
"""

from __future__ import annotations

import contextlib
import queue
import threading
from typing import TYPE_CHECKING, TextIO

from google.protobuf.message import Message

from recorder.view_server import LOOPBACK
from schemas.topics import CAMERA

if TYPE_CHECKING:
    from recorder.view import TrialView

_QUEUE_SIZE = 256
_SENTINEL = None
FLUSH_EVERY_NS = 100_000_000
"""The live traces are sent every 0.1 s of log time: the viewer lags the rig by about that."""


class LiveView:
    """A Rerun trial view fed from a worker thread. Build with :meth:`start`."""

    def __init__(self, view: TrialView, *, stderr: TextIO) -> None:
        self._view = view
        self._stderr = stderr
        self._queue: queue.Queue[tuple[str, int, Message] | None] = queue.Queue(_QUEUE_SIZE)
        self.dropped = 0
        self.failed = False
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()

    @classmethod
    def start(cls, destination: str, *, stderr: TextIO, bind: str = LOOPBACK) -> LiveView | None:
        """``destination``: "spawn" (start a viewer, listening on ``bind``), a path ending
        ``.rrd``, or a ``rerun+http://`` URL of a running viewer. Returns None (with a warning)
        on failure."""
        live: LiveView | None = None
        try:
            # Imported here: vt-record without --rerun never loads the Rerun SDK.
            from recorder.view import TrialView, default_blueprint, open_stream
            from recorder.view_server import is_rerun_url, spawn

            def stopped(text: str) -> None:
                if live is not None:
                    live.failed = True
                _warn(stderr, f"live view stopped: {text}")

            # Strict while it is set up: a failure then is "disabled", not "stopped".
            view = TrialView(strict=True, flush_every_ns=FLUSH_EVERY_NS, on_failure=stopped)
            rec = open_stream("vt-record live view")
            blueprint = default_blueprint(estimates=False)  # the rig logs no estimates
            if destination == "spawn":
                spawn(rec, blueprint=blueprint, bind=bind)
            elif is_rerun_url(destination):
                rec.connect_grpc(destination, default_blueprint=blueprint)
            else:
                rec.save(destination, default_blueprint=blueprint)
            view.attach(rec)
            view.strict = False
        except Exception as exc:
            _warn(stderr, f"live view disabled: {exc}")
            return None
        live = cls(view, stderr=stderr)
        return live

    def sink(self, topic: str, log_time_ns: int, publish_time_ns: int, message: Message) -> None:
        """A rig sink: never blocks, never raises."""
        if self.failed:
            return
        try:
            self._queue.put_nowait((topic, log_time_ns, message))
        except queue.Full:
            self.dropped += 1

    def close(self) -> None:
        """Flush what is queued (briefly), stop the worker and finish the sink (an .rrd gets
        its footer: ``rerun rrd verify`` passes)."""
        with contextlib.suppress(queue.Full):
            self._queue.put(_SENTINEL, timeout=1.0)
        self._thread.join(timeout=5.0)
        rec = self._view.rec
        if rec is not None:
            with contextlib.suppress(Exception):
                rec.flush()
                rec.disconnect()

    def _run(self) -> None:
        view = self._view
        while True:
            item = self._queue.get()
            if item is None:
                view.flush_columns()
                return
            if self.failed or not view.active:
                continue
            topic, log_time_ns, message = item
            if topic == CAMERA and self._queue.qsize() > _QUEUE_SIZE // 2:
                self.dropped += 1
                continue
            try:
                view.raw(topic, log_time_ns, message)
            except Exception as exc:  # a malformed message: the view stops, not the recording
                self.failed = True
                _warn(self._stderr, f"live view stopped: {exc}")


def _warn(stderr: TextIO, text: str) -> None:
    with contextlib.suppress(Exception):
        stderr.write(f"vt-record: warning: {text}\n")
        stderr.flush()
