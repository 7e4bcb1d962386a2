"""A laboratory balance on a serial line, A&D-style: send ``Q`` + CR LF, read one line.

Reply lines look like ``ST,+00123.45  g``: a two-letter header (``ST`` stable, ``US``
unstable, ``OL`` overload; ``QT``/``WT`` are accepted as stable), a comma, the signed value
and the unit, which must be grams. Unstable readings are repeated until stable or until
``settle_timeout_s``; no reply within ``timeout_s`` is a :class:`DeviceError`.
"""

from __future__ import annotations

import re
import threading
from typing import Final

import serial

from rigs.hardware._serial import SERIAL_ERRORS, error_text, open_serial
from rigs.hardware._waiting import poll_until
from rigs.hardware.config import ScaleConfig
from schemas.errors import DeviceError

_REPLY: Final = re.compile(
    r"^(?P<header>[A-Z]{2}),\s*(?P<value>[+-]?\s*\d+(?:\.\d*)?)\s*(?P<unit>[A-Za-z]*)\s*$"
)
_STABLE: Final = ("ST", "QT", "WT")


class SerialScale:
    """Implements :class:`rigs.rig.Scale`."""

    def __init__(self, config: ScaleConfig) -> None:
        self.config = config
        self._port: serial.Serial | None = None
        self._lock = threading.Lock()

    @property
    def name(self) -> str:
        return f"scale on {self.config.port}"

    def connect(self) -> None:
        if self._port is None:
            self._port = open_serial(
                self.name,
                self.config.port,
                baudrate=self.config.baudrate,
                timeout_s=self.config.timeout_s,
            )

    def read_g(self) -> float:
        """One stable reading, grams (including the container)."""
        _header, grams = poll_until(
            self._read_once,
            lambda reading: reading[0] in _STABLE,
            timeout_s=self.config.settle_timeout_s,
            period_s=0.1,
            timeout_error=lambda reading: DeviceError(
                f"{self.name}: no stable reading within {self.config.settle_timeout_s:g} s "
                f"(last {reading[1]:g} g, {reading[0]})"
            ),
        )
        return grams

    def read_any_g(self) -> float:
        """One reading, grams, stable or not (a cup being filled never settles)."""
        return self._read_once()[1]

    def volume_ml(self, grams: float) -> float:
        """Liquid volume for a reading: ``(grams - tare_g) / density_g_ml``."""
        return (grams - self.config.tare_g) / self.config.density_g_ml

    def close(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            port.close()

    def _read_once(self) -> tuple[str, float]:
        with self._lock:
            port = self._port
            if port is None:
                raise DeviceError(f"{self.name}: not connected")
            try:
                port.reset_input_buffer()
                port.write(f"{self.config.command}\r\n".encode("ascii"))
                raw = port.readline()
            except SERIAL_ERRORS as exc:
                raise DeviceError(f"{self.name}: port lost ({error_text(exc)})") from None
        if not raw.endswith(b"\n"):
            raise DeviceError(
                f"{self.name}: no answer to {self.config.command!r} within "
                f"{self.config.timeout_s:g} s (check baudrate and the balance's interface settings)"
            )
        line = raw.decode("ascii", errors="replace").strip()
        match = _REPLY.match(line)
        if match is None:
            raise DeviceError(f"{self.name}: unreadable reply {line!r}")
        header = match["header"]
        if header == "OL":
            raise DeviceError(f"{self.name}: overload (is something heavy on the pan?)")
        unit = match["unit"]
        if unit != "g":
            raise DeviceError(f"{self.name}: reports in {unit!r}; set the balance to grams")
        return header, float(match["value"].replace(" ", ""))
