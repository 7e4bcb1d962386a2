"""The magnetic skin over a serial port (pyserial): ASCII or binary frames of 27 values."""

from __future__ import annotations

import time

import serial

from rigs.hardware._serial import SERIAL_ERRORS, error_text, open_serial
from rigs.hardware.config import TactileConfig
from rigs.hardware.tactile_frames import FrameParser, make_parser
from schemas.errors import DeviceError
from schemas.tactile import N_CHANNELS

_READ_TIMEOUT_S = 0.05
"""Longest a read blocks, so the capture thread notices a stop request quickly."""


class SerialTactileSensor:
    """Implements :class:`rigs.rig.TactileSensor`.

    :meth:`read_frames` returns what arrived since the last call, each frame with the
    ``time.monotonic_ns()`` at which its last byte was read; it blocks for at most 50 ms.
    Values are multiplied by ``scale_ut_per_count`` (one factor or one per channel).
    """

    def __init__(self, config: TactileConfig) -> None:
        self.config = config
        self.sensor_id = config.sensor_id or _default_sensor_id(config.port)
        self.rate_hz = config.rate_hz
        self._parser: FrameParser = make_parser(config.format)
        self._port: serial.Serial | None = None
        scale = config.scale_ut_per_count
        self._scale = scale * N_CHANNELS if len(scale) == 1 else scale
        self._unit = scale == (1.0,)

    @property
    def name(self) -> str:
        return f"tactile skin on {self.config.port}"

    @property
    def bad_frames(self) -> int:
        return self._parser.bad_frames

    def connect(self) -> None:
        if self._port is not None:
            return
        port = open_serial(
            self.name, self.config.port, baudrate=self.config.baudrate, timeout_s=_READ_TIMEOUT_S
        )
        self._port = port
        if self.config.start_command:
            self._write(self.config.start_command.encode("ascii"))
        self.flush()

    def flush(self) -> None:
        """Discard buffered bytes, so no stale frame gets a fresh timestamp."""
        if self._port is None:
            raise DeviceError(f"{self.name}: not connected")
        try:
            self._port.reset_input_buffer()
        except SERIAL_ERRORS as exc:
            raise DeviceError(f"{self.name}: {exc}") from None
        self._parser.reset()

    def read_frames(self) -> list[tuple[int, tuple[float, ...]]]:
        """Frames completed since the last call as ``(receive_monotonic_ns, values_ut)``."""
        port = self._port
        if port is None:
            raise DeviceError(f"{self.name}: not connected")
        try:
            data = port.read(max(1, port.in_waiting))
        except SERIAL_ERRORS as exc:
            raise DeviceError(f"{self.name}: port lost ({error_text(exc)}); unplugged?") from None
        if not data:
            return []
        received_ns = time.monotonic_ns()
        frames = self._parser.feed(data)
        if self._unit:
            return [(received_ns, f) for f in frames]
        scale = self._scale
        return [(received_ns, tuple(v * s for v, s in zip(f, scale, strict=True))) for f in frames]

    def close(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            port.close()

    def _write(self, data: bytes) -> None:
        assert self._port is not None
        try:
            self._port.write(data)
        except SERIAL_ERRORS as exc:
            raise DeviceError(f"{self.name}: write failed ({error_text(exc)})") from None


def _default_sensor_id(port: str) -> str:
    """The id of a skin whose config names none: its USB adapter's serial number, or the port
    (``port-<device>``: another skin on the same port gets the same id, so the docs ask for a
    ``sensor_id``)."""
    try:
        from serial.tools import list_ports

        serial_number = next(
            (p.serial_number for p in list_ports.comports() if p.device == port), None
        )
    except (ImportError, OSError):
        serial_number = None
    if serial_number:
        return f"usb-{serial_number}"
    return f"port-{port}"
