"""Pseudo-terminal device ends (Linux and macOS)."""

from __future__ import annotations

import contextlib
import os
import select
import threading
import tty


class PtyDevice:
    """The device side of a pseudo-terminal. The host opens :attr:`path` like a serial port.

    :meth:`unplug` closes the device side: the host's next read fails as it would when a USB
    serial adapter is pulled.
    """

    def __init__(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing: a byte is a byte
        self.path = os.ttyname(self._slave)
        self._write_lock = threading.Lock()
        self.closed = False

    def fileno(self) -> int:
        return self._master

    def write(self, data: bytes) -> None:
        """Send bytes to the host (all of them; raises OSError once unplugged)."""
        with self._write_lock:
            view = memoryview(data)
            while view:
                written = os.write(self._master, view)
                view = view[written:]

    def read(self, timeout_s: float) -> bytes:
        """Bytes the host sent, waiting at most ``timeout_s``; b"" if none (or closed)."""
        if self.closed:
            return b""
        try:
            ready, _, _ = select.select([self._master], [], [], timeout_s)
            return os.read(self._master, 4096) if ready else b""
        except (OSError, ValueError):
            return b""

    def unplug(self) -> None:
        """Close the device end; the host sees the port vanish."""
        self.close()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class NullModem:
    """Two pseudo-terminals joined back to back: bytes written on one path come out of the other.

    :attr:`device_path` is for the emulated device (e.g. a pymodbus serial server),
    :attr:`host_path` for the driver under test. :meth:`cut` stops forwarding (a cable pulled
    out while both ends stay open: the host just stops getting answers).
    """

    def __init__(self) -> None:
        self._device = PtyDevice()
        self._host = PtyDevice()
        self.device_path = self._device.path
        self.host_path = self._host.path
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._forward, name="null modem", daemon=True)
        self._thread.start()

    def cut(self) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def to_host(self, data: bytes) -> None:
        """Bytes the host receives as if the device had sent them (e.g. a late answer to a
        request the host has given up on)."""
        self._host.write(data)

    def close(self) -> None:
        self.cut()
        self._device.close()
        self._host.close()

    def _forward(self) -> None:
        ends = {self._device.fileno(): self._host, self._host.fileno(): self._device}
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select(list(ends), [], [], 0.02)
            except (OSError, ValueError):
                return
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                    if data:
                        ends[fd].write(data)
                except OSError:
                    continue  # nobody has that end open yet: the bytes are lost, like a line
