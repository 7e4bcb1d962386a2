"""Capture threads: one per streaming device, so a slow or stuck device never holds up another.

A :class:`CaptureStream` runs its :meth:`~CaptureStream.step` in a loop on its own daemon
thread until asked to stop. ``step`` reads the device, publishes what it read and returns how
many samples it published. Any exception ends the thread: it is kept as a
:class:`schemas.errors.DeviceError` naming the device and handed to ``on_fault``, for the
protocol thread to raise from its next ``wait``. A device that blocks instead of failing is
caught by the rig's watchdog through :meth:`~CaptureStream.silent_for_ns`.
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable

from schemas.errors import DeviceError, VtError

FaultHandler = Callable[[DeviceError], None]


class CaptureStream(ABC):
    """One device's capture loop. ``drops`` counts samples known lost (bad frames, gaps)."""

    def __init__(
        self, *, device: str, topic: str, timeout_s: float, on_fault: FaultHandler
    ) -> None:
        self.device = device
        self.topic = topic
        self.timeout_s = timeout_s
        self.samples = 0
        self.drops = 0
        self.error: DeviceError | None = None
        self._on_fault = on_fault
        self._stop = threading.Event()
        self._last_sample_ns = 0
        self._thread = threading.Thread(target=self._run, name=f"capture {topic}", daemon=True)

    @abstractmethod
    def step(self) -> int:
        """Read the device once (blocking briefly), publish, return the samples published."""

    def prepare(self) -> None:
        """Called on the starting thread just before the loop starts (flush buffers, ...)."""
        return None

    # -- control -------------------------------------------------------------------------------

    def start(self) -> None:
        self.prepare()
        self._last_sample_ns = time.monotonic_ns()
        self._thread.start()

    def request_stop(self) -> None:
        self._stop.set()

    def join(self, timeout_s: float) -> bool:
        """Wait for the thread to end; False if it is still blocked in the device."""
        if self._thread.ident is not None:
            self._thread.join(timeout_s)
        return not self._thread.is_alive()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def sleep_until(self, monotonic_ns: int) -> bool:
        """Sleep until the given ``time.monotonic_ns()``; False if a stop was requested."""
        delay_s = (monotonic_ns - time.monotonic_ns()) / 1e9
        return not self._stop.wait(delay_s) if delay_s > 0 else not self._stop.is_set()

    def silent_for_ns(self, now_monotonic_ns: int) -> int:
        """Time since the last sample (or since the start, before the first)."""
        return now_monotonic_ns - self._last_sample_ns

    # -- loop ----------------------------------------------------------------------------------

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                published = self.step()
                if published:
                    self.samples += published
                    self._last_sample_ns = time.monotonic_ns()
        except DeviceError as exc:
            self._fail(exc)
        except VtError as exc:
            self._fail(DeviceError(f"{self.device}: {exc}"))
        except Exception as exc:  # a driver bug must still end the trial with a message
            self._fail(DeviceError(f"{self.device}: {type(exc).__name__}: {exc}"))

    def _fail(self, error: DeviceError) -> None:
        self.error = error
        self._on_fault(error)
