"""Robotiq 2F-85 over Modbus RTU (pymodbus), per the gripper's instruction manual.

Register map (docs/hardware.md, "Gripper"); each register holds two bytes, high byte first:

- Requests, written with function 16 at 1000 (0x03E8), three registers:
  ``1000 = ACTION_REQUEST << 8``, ``1001 = rPR`` (position request, 0 = open, 255 = closed),
  ``1002 = rSP << 8 | rFR`` (speed and force, 0-255). ACTION_REQUEST bits: rACT 0 (activate),
  rGTO 3 (go to the requested position), rATR 4 (automatic release), rARD 5.
- Status, read with function 4 at 2000 (0x07D0), three registers:
  ``2000 = GRIPPER_STATUS << 8``, ``2001 = gFLT << 8 | gPR``, ``2002 = gPO << 8 | gCU``.
  GRIPPER_STATUS bits: gACT 0, gGTO 3, gSTA 4-5 (3 = activation complete), gOBJ 6-7
  (0 moving, 1 stopped on contact while opening, 2 stopped on contact while closing,
  3 at the requested position). gPO is the finger position (counts), gCU the motor current
  (x 10 mA).

Speed and force map linearly onto the 2F-85's ranges: 20-150 mm/s and 20-235 N to 0-255.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import Final

from pymodbus.client import ModbusSerialClient
from pymodbus.exceptions import ModbusException
from pymodbus.framer import FramerType

from rigs.hardware._waiting import poll_until
from rigs.hardware.config import ROBOTIQ_FORCE_RANGE_N, ROBOTIQ_SPEED_RANGE_M_S, GripperConfig
from schemas.errors import DeviceError
from schemas.vt_liquid_pb2 import GripperState

# pymodbus logs every timeout; our DeviceError says it once. A host app that configures
# logging still sees them.
logging.getLogger("pymodbus").addHandler(logging.NullHandler())

REQUEST_ADDRESS: Final = 0x03E8
STATUS_ADDRESS: Final = 0x07D0
_READ_INPUT_REGISTERS = 0x04  # Modbus function codes of the two requests the driver makes
_WRITE_MULTIPLE_REGISTERS = 0x10
RACT: Final = 0x01
RGTO: Final = 0x08
GSTA_ACTIVE: Final = 3
GOBJ_MOVING, GOBJ_CONTACT_OPENING, GOBJ_CONTACT_CLOSING, GOBJ_AT_REQUEST = 0, 1, 2, 3

FAULTS: Final = {
    0x05: "action delayed: activation must complete first",
    0x07: "the activation bit must be set before an action",
    0x08: "maximum operating temperature exceeded",
    0x09: "no communication for at least 1 s",
    0x0A: "under minimum operating voltage",
    0x0B: "automatic release in progress",
    0x0C: "internal fault",
    0x0D: "activation fault",
    0x0E: "overcurrent triggered",
    0x0F: "automatic release completed",
}


@dataclass(frozen=True, slots=True)
class RobotiqStatus:
    """One decoded status read."""

    activated: bool
    """gACT."""
    going: bool
    """gGTO."""
    activation: int
    """gSTA: 0 reset, 1 activating, 3 active."""
    object_status: int
    """gOBJ."""
    fault: int
    """gFLT (0 = none)."""
    position_request: int
    """gPR, echo of the requested position, counts."""
    position_counts: int
    """gPO, counts (0 = open, 255 = closed)."""
    current_ma: float
    """From gCU (x 10 mA)."""

    @property
    def object_detected(self) -> bool:
        return self.object_status in (GOBJ_CONTACT_OPENING, GOBJ_CONTACT_CLOSING)


def encode_request(*, activate: bool, go: bool, position: int, speed: int, force: int) -> list[int]:
    """The three request registers at 1000 (bytes 0-255 each)."""
    for name, value in (("position", position), ("speed", speed), ("force", force)):
        if not 0 <= value <= 255:
            raise ValueError(f"{name} byte {value} outside 0..255")
    action = (RACT if activate else 0) | (RGTO if go else 0)
    return [action << 8, position, (speed << 8) | force]


def decode_status(registers: list[int]) -> RobotiqStatus:
    """Decode the three status registers read at 2000."""
    if len(registers) != 3:
        raise ValueError(f"expected 3 status registers, got {len(registers)}")
    status = registers[0] >> 8
    return RobotiqStatus(
        activated=bool(status & 0x01),
        going=bool(status & 0x08),
        activation=(status >> 4) & 0x03,
        object_status=(status >> 6) & 0x03,
        fault=(registers[1] >> 8) & 0x0F,
        position_request=registers[1] & 0xFF,
        position_counts=registers[2] >> 8,
        current_ma=10.0 * (registers[2] & 0xFF),
    )


def force_to_byte(force_n: float) -> int:
    """Grip force (N) to the rFR byte: 20-235 N onto 0-255, clamped."""
    low, high = ROBOTIQ_FORCE_RANGE_N
    return _to_byte((force_n - low) / (high - low))


def speed_to_byte(speed_m_s: float) -> int:
    """Finger speed (m/s) to the rSP byte: 20-150 mm/s onto 0-255, clamped."""
    low, high = ROBOTIQ_SPEED_RANGE_M_S
    return _to_byte((speed_m_s - low) / (high - low))


def byte_to_force_n(value: int) -> float:
    low, high = ROBOTIQ_FORCE_RANGE_N
    return low + (high - low) * value / 255.0


def _to_byte(fraction: float) -> int:
    if fraction != fraction:  # NaN
        raise ValueError("NaN command value")
    return max(0, min(255, round(255.0 * fraction)))


class Robotiq2F85:
    """Implements :class:`rigs.rig.Gripper`. Thread-safe: transactions are serialised."""

    def __init__(self, config: GripperConfig) -> None:
        self.config = config
        self._client: ModbusSerialClient | None = None
        self._lock = threading.Lock()
        self._force_n = ROBOTIQ_FORCE_RANGE_N[0]
        self.failed_polls = 0

    @property
    def name(self) -> str:
        return f"gripper (Robotiq 2F-85, unit {self.config.device_id} on {self.config.port})"

    @property
    def max_force_n(self) -> float:
        return self.config.max_force_n

    # -- lifecycle ---------------------------------------------------------------------------

    def connect(self) -> None:
        """Open the port, check the gripper answers, and activate it (see ``reactivate``)."""
        if self._client is not None:
            return
        cfg = self.config
        client = ModbusSerialClient(
            cfg.port,
            framer=FramerType.RTU,
            baudrate=cfg.baudrate,
            bytesize=8,
            parity=cfg.parity,
            stopbits=cfg.stopbits,
            timeout=cfg.timeout_s,
            retries=cfg.retries,
        )
        if not client.connect():
            client.close()
            raise DeviceError(
                f"{self.name}: cannot open serial port {cfg.port} (plugged in? 'dialout' group?)"
            )
        self._client = client
        try:
            status = self.read_status()
            if cfg.reactivate or not (status.activated and status.activation == GSTA_ACTIVE):
                self.activate()
        except BaseException:
            self.close()
            raise

    def activate(self) -> None:
        """Reset, then set rACT and wait for gSTA = 3 (the fingers open and close once)."""
        self._write(encode_request(activate=False, go=False, position=0, speed=0, force=0))
        self._write(encode_request(activate=True, go=False, position=0, speed=0, force=0))

        def status() -> RobotiqStatus:
            got = self.read_status()
            if got.activation != GSTA_ACTIVE and got.fault and got.fault not in (0x05,):
                raise DeviceError(f"{self.name}: activation failed: {_fault_text(got.fault)}")
            return got

        poll_until(
            status,
            lambda got: got.activation == GSTA_ACTIVE,
            timeout_s=self.config.activate_timeout_s,
            period_s=0.05,
            timeout_error=lambda got: DeviceError(
                f"{self.name}: not active {self.config.activate_timeout_s:g} s after "
                f"activation (gSTA = {got.activation}); is it powered and free to move?"
            ),
        )

    def close(self) -> None:
        """Release the port; the fingers stay where they are (opening could drop the cup)."""
        with self._lock:
            client, self._client = self._client, None
        if client is not None:
            client.close()

    # -- commands ----------------------------------------------------------------------------

    def command(self, *, position_m: float, speed_m_s: float, force_n: float) -> None:
        """Move towards an opening of ``position_m`` (0 = closed), stopping on contact with
        ``force_n``; values outside the gripper's ranges are clamped (force also to
        ``max_force_n``)."""
        force_n = min(force_n, self.config.max_force_n)
        request = encode_request(
            activate=True,
            go=True,
            position=self.position_to_counts(position_m),
            speed=speed_to_byte(speed_m_s),
            force=force_to_byte(force_n),
        )
        self._write(request)
        self._force_n = byte_to_force_n(request[2] & 0xFF)

    def open(self) -> None:
        """Open fully at ``open_speed_m_s`` with the lowest force."""
        self.command(
            position_m=self.config.stroke_m,
            speed_m_s=self.config.open_speed_m_s,
            force_n=ROBOTIQ_FORCE_RANGE_N[0],
        )

    # -- state -------------------------------------------------------------------------------

    def read_status(self) -> RobotiqStatus:
        return decode_status(self._read(STATUS_ADDRESS, 3))

    def state_message(self, status: RobotiqStatus, *, capture_time_ns: int) -> GripperState:
        """``force_n`` is the force setting the gripper holds with once stopped on an object
        (the 2F-85 has no force sensor), 0 otherwise."""
        return GripperState(
            capture_time_ns=capture_time_ns,
            position_m=self.counts_to_position_m(status.position_counts),
            force_n=self._force_n if status.object_detected else 0.0,
            object_detected=status.object_detected,
            fault=status.fault,
        )

    def position_to_counts(self, position_m: float) -> int:
        """Opening (m) to a position request, by the calibrated open/closed counts."""
        if position_m != position_m:
            raise ValueError("NaN gripper position")
        cfg = self.config
        fraction = min(1.0, max(0.0, position_m / cfg.stroke_m))
        return round(cfg.closed_counts - fraction * (cfg.closed_counts - cfg.open_counts))

    def counts_to_position_m(self, counts: int) -> float:
        cfg = self.config
        fraction = (cfg.closed_counts - counts) / (cfg.closed_counts - cfg.open_counts)
        return cfg.stroke_m * min(1.0, max(0.0, fraction))

    # -- transport ---------------------------------------------------------------------------

    def _write(self, registers: list[int]) -> None:
        with self._lock:
            client = self._require_client()
            try:
                response = client.write_registers(
                    REQUEST_ADDRESS, registers, device_id=self.config.device_id
                )
            except ModbusException as exc:
                raise DeviceError(f"{self.name}: no answer to a request write ({exc})") from None
        if response.isError():
            raise DeviceError(f"{self.name}: request write refused ({response})")
        if response.function_code != _WRITE_MULTIPLE_REGISTERS:
            raise DeviceError(
                f"{self.name}: the answer does not fit the request write (function "
                f"{response.function_code}): a late answer to an earlier request?"
            )

    def _read(self, address: int, count: int) -> list[int]:
        with self._lock:
            client = self._require_client()
            try:
                response = client.read_input_registers(
                    address, count=count, device_id=self.config.device_id
                )
            except ModbusException as exc:
                raise DeviceError(
                    f"{self.name}: no answer to a status read within "
                    f"{self.config.timeout_s:g} s ({exc}); check device_id, baudrate and 24 V"
                ) from None
        if response.isError():
            raise DeviceError(f"{self.name}: status read refused ({response})")
        registers = list(getattr(response, "registers", None) or [])
        if response.function_code != _READ_INPUT_REGISTERS or len(registers) != count:
            raise DeviceError(
                f"{self.name}: the answer does not fit the status read (function "
                f"{response.function_code}, {len(registers)} registers): a late answer to an "
                "earlier request?"
            )
        return registers

    def _require_client(self) -> ModbusSerialClient:
        if self._client is None:
            raise DeviceError(f"{self.name}: not connected")
        return self._client


def _fault_text(code: int) -> str:
    return f"fault 0x{code:02X} ({FAULTS.get(code, 'unknown')})"
