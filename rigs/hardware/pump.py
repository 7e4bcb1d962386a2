"""The pump controller over a serial line: a small line protocol (docs/hardware.md, "Pump").

Host to pump, one command per line, ASCII, ``\\n``-terminated::

    ID            -> OK <model> <firmware>
    ON            -> OK ON
    OFF           -> OK OFF
    FLOW <ml_s>   -> OK FLOW <ml_s>        (decimal ml/s, two places, e.g. FLOW 5.00)
    STATE         -> OK <ON|OFF> <ml_s>

Every command gets exactly one reply line, ``OK ...`` or ``ERR <code> <text>``; lines starting
with ``#`` are the firmware's log output and are skipped. No reply within ``timeout_s`` is a
:class:`DeviceError`, and so is ``ERR``. The pump is switched off on connect and on close.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import serial

from rigs.hardware._serial import SERIAL_ERRORS, error_text, open_serial
from rigs.hardware.config import PumpConfig
from schemas.errors import ConfigError, DeviceError
from schemas.vt_liquid_pb2 import PumpState

PumpListener = Callable[[PumpState], None]
"""Called (on the commanding thread) after each change of the pump's on/off state or flow."""


class SerialPump:
    """Implements :class:`rigs.rig.Pump`. Thread-safe: one command at a time."""

    def __init__(self, config: PumpConfig, *, on_change: PumpListener | None = None) -> None:
        self.config = config
        self.identity = ""
        self.on_change = on_change
        self._port: serial.Serial | None = None
        self._lock = threading.Lock()
        self._on = False
        self._flow_ml_s = config.default_flow_ml_s

    @property
    def name(self) -> str:
        return f"pump on {self.config.port}"

    @property
    def on(self) -> bool:
        return self._on

    @property
    def flow_ml_s(self) -> float:
        """The commanded flow, ml/s (also while off: the flow it runs at when switched on)."""
        return self._flow_ml_s

    @property
    def calibration_tolerance_frac(self) -> float:
        """The config's ``calibration_tolerance_frac``."""
        return self.config.calibration_tolerance_frac

    def connect(self) -> None:
        if self._port is not None:
            return
        self._port = open_serial(
            self.name,
            self.config.port,
            baudrate=self.config.baudrate,
            timeout_s=self.config.timeout_s,
        )
        try:
            self._port.reset_input_buffer()
            self.identity = self.request("ID")
            self.request("OFF")
            self.request(f"FLOW {self._flow_ml_s:.2f}")
        except BaseException:
            self.close()
            raise
        self._on = False

    def set(self, *, on: bool, flow_ml_s: float | None = None, source: str = "protocol") -> None:
        """Switch the pump and optionally change the flow (ml/s; None keeps the current).

        The flow is sent before switching on, so the pump never runs at a stale rate.
        Raises :class:`ConfigError` for a flow outside 0..``max_flow_ml_s``.
        """
        changed = False
        if flow_ml_s is not None and flow_ml_s != self._flow_ml_s:
            if not 0.0 <= flow_ml_s <= self.config.max_flow_ml_s:
                raise ConfigError(
                    f"pump flow {flow_ml_s:g} ml/s outside 0..{self.config.max_flow_ml_s:g} "
                    f"(max_flow_ml_s in [pump])"
                )
            self.request(f"FLOW {flow_ml_s:.2f}")
            self._flow_ml_s = float(flow_ml_s)
            changed = True
        if on != self._on:
            self.request("ON" if on else "OFF")
            self._on = on
            changed = True
        if changed and self.on_change is not None:
            self.on_change(self.state(source=source))

    def state(self, *, source: str = "protocol") -> PumpState:
        """The commanded state as a message (``capture_time_ns`` left for the caller)."""
        return PumpState(on=self._on, commanded_flow_ml_s=self._flow_ml_s, source=source)

    def request(self, command: str) -> str:
        """Send one command line; return the text after ``OK`` (DeviceError on ERR/no answer)."""
        with self._lock:
            port = self._port
            if port is None:
                raise DeviceError(f"{self.name}: not connected")
            try:
                port.reset_input_buffer()  # a late reply to an earlier command is stale now
                port.write(f"{command}\n".encode("ascii"))
                return self._reply(port, command)
            except SERIAL_ERRORS as exc:
                raise DeviceError(f"{self.name}: port lost ({error_text(exc)})") from None

    def _reply(self, port: serial.Serial, command: str) -> str:
        deadline = time.monotonic() + self.config.timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DeviceError(
                    f"{self.name}: no answer to {command!r} within {self.config.timeout_s:g} s"
                )
            port.timeout = remaining
            raw = port.readline()
            if not raw.endswith(b"\n"):
                continue  # timed out mid-line or nothing: the loop checks the deadline
            line = raw.decode("ascii", errors="replace").strip()
            if not line or line.startswith("#"):
                continue
            word, _, rest = line.partition(" ")
            if word == "OK":
                return rest
            if word == "ERR":
                raise DeviceError(f"{self.name}: refused {command!r}: {rest}")
            raise DeviceError(f"{self.name}: unexpected reply {line!r} to {command!r}")

    def close(self) -> None:
        """Switch off (best effort) and release the port; safe to call twice."""
        if self._port is None:
            return
        try:
            self.request("OFF")  # also when we think it is off: the pump's state wins
            self._on = False
        except DeviceError:
            pass  # the port is going away either way; the caller already has the first error
        finally:
            port, self._port = self._port, None
            if port is not None:
                port.close()
