"""An emulated Robotiq 2F-85: a register model behind a real pymodbus RTU server.

:class:`Robotiq2F85Model` holds the request registers (1000-1002) and computes the status
registers (2000-2002) from elapsed time: activation takes ``activation_s`` and completes with
the fingers open; after rGTO the finger position gPO moves towards rPR at the commanded speed
(rSP 0-255 onto 20-150 mm/s over the 85 mm, 255-count stroke) and, when closing past
``object_counts``, stops there with gOBJ = 2 (contact while closing); reaching rPR gives
gOBJ = 3. A go-to request before activation raises fault 0x07. gCU reads 0 when idle, 0.2 A
while moving and grows with the force byte while holding an object.

:class:`Robotiq2F85Emulator` serves the model on the device end of a :class:`NullModem` with
pymodbus's ``ModbusSerialServer`` (RTU framing), on its own thread and event loop.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable
from typing import Any

from pymodbus.constants import ExcCodes
from pymodbus.exceptions import NoSuchIdException
from pymodbus.server import ModbusSerialServer
from pymodbus.simulator import DataType, SimData, SimDevice

from rigs.hardware.emulators.pty import NullModem
from rigs.hardware.robotiq import (
    GOBJ_AT_REQUEST,
    GOBJ_CONTACT_CLOSING,
    GOBJ_MOVING,
    RACT,
    REQUEST_ADDRESS,
    RGTO,
    STATUS_ADDRESS,
)

_COUNTS_PER_M = 255 / 0.085


class Robotiq2F85Model:
    """The gripper's registers and finger motion; ``now`` is a monotonic clock in seconds."""

    def __init__(
        self,
        *,
        object_counts: int | None = None,
        activation_s: float = 0.1,
        now: Callable[[], float] = time.monotonic,
    ) -> None:
        self.object_counts = object_counts
        self.activation_s = activation_s
        self._now = now
        self._lock = threading.Lock()
        self.requests = [0, 0, 0]
        self.position = 0.0
        """gPO, counts, as a float while moving."""
        self.activation = 0
        self.object_status = GOBJ_AT_REQUEST
        self.fault = 0
        self._activation_started = 0.0
        self._last = now()

    @property
    def action(self) -> int:
        return self.requests[0] >> 8

    @property
    def position_request(self) -> int:
        return self.requests[1] & 0xFF

    @property
    def speed(self) -> int:
        return self.requests[2] >> 8

    @property
    def force(self) -> int:
        return self.requests[2] & 0xFF

    def write(self, address: int, values: list[int]) -> None:
        """Function 16 at ``address`` (within 1000-1002)."""
        with self._lock:
            self._advance()
            was_active = bool(self.action & RACT)
            for i, value in enumerate(values):
                self.requests[address - REQUEST_ADDRESS + i] = value & 0xFFFF
            active = bool(self.action & RACT)
            if not active:
                self.activation, self.fault = 0, 0
            elif not was_active:
                self.activation = 1
                self._activation_started = self._now()
            if self.action & RGTO:
                if self.activation != 3:
                    self.fault = 0x07 if not active else 0x05
                else:
                    self.object_status = GOBJ_MOVING

    def status_registers(self) -> list[int]:
        """The three status registers at 2000, as of now."""
        with self._lock:
            self._advance()
            status = (
                (1 if self.action & RACT else 0)
                | (0x08 if self.action & RGTO else 0)
                | (self.activation << 4)
                | (self.object_status << 6)
            )
            return [
                status << 8,
                (self.fault << 8) | self.position_request,
                (round(self.position) << 8) | self._current(),
            ]

    def _current(self) -> int:
        if self.object_status == GOBJ_MOVING:
            return 20
        if self.object_status == GOBJ_CONTACT_CLOSING:
            return 20 + self.force // 4
        return 0

    def _advance(self) -> None:
        now = self._now()
        dt, self._last = now - self._last, now
        if self.activation == 1 and now - self._activation_started >= self.activation_s:
            self.activation, self.position = 3, 0.0
            self.object_status = GOBJ_AT_REQUEST
        if self.activation != 3 or not self.action & RGTO:
            return
        target = float(self.position_request)
        step = (0.020 + 0.130 * self.speed / 255) * _COUNTS_PER_M * dt
        if self.position < target:  # closing
            stop = self._stop_at(target)
            self.position = min(self.position + step, stop)
            if self.position < stop:
                self.object_status = GOBJ_MOVING
            else:
                contact = stop < target
                self.object_status = GOBJ_CONTACT_CLOSING if contact else GOBJ_AT_REQUEST
        elif self.position > target:  # opening
            self.position = max(self.position - step, target)
            at_target = self.position == target
            self.object_status = GOBJ_AT_REQUEST if at_target else GOBJ_MOVING
        elif self.object_status == GOBJ_MOVING:
            self.object_status = GOBJ_AT_REQUEST

    def _stop_at(self, target: float) -> float:
        """Where closing towards ``target`` ends: at the object, if one is in the way."""
        obj = self.object_counts
        if obj is not None and self.position <= obj < target:
            return float(obj)
        return target


class Robotiq2F85Emulator:
    """Serves a :class:`Robotiq2F85Model` over Modbus RTU; the driver opens :attr:`port`."""

    def __init__(
        self,
        model: Robotiq2F85Model | None = None,
        *,
        device_id: int = 9,
        baudrate: int = 115200,
    ) -> None:
        self.model = model or Robotiq2F85Model()
        self.device_id = device_id
        self.baudrate = baudrate
        self.link = NullModem()
        self.port = self.link.host_path
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._stopped: asyncio.Event | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._serve, name="robotiq emulator", daemon=True)

    def start(self) -> Robotiq2F85Emulator:
        self._thread.start()
        if not self._ready.wait(5.0) or self._error is not None:
            raise RuntimeError(f"Modbus RTU server did not start: {self._error}")
        return self

    def unplug(self) -> None:
        """The cable is pulled: requests go unanswered."""
        self.link.cut()

    def stop(self) -> None:
        if self._thread.is_alive() and self._stopped is not None:
            self._loop.call_soon_threadsafe(self._stopped.set)
            self._thread.join(5.0)
        self.link.close()

    def _device(self) -> SimDevice:
        model = self.model

        async def action(
            function_code: int,
            start_address: int,
            address: int,
            count: int,
            registers: list[int],
            values: list[int] | list[bool] | None,
        ) -> ExcCodes | None:
            if function_code == 16 and values is not None:
                model.write(address, [int(v) for v in values])
            elif function_code == 4:
                offset = STATUS_ADDRESS - start_address
                registers[offset : offset + 3] = model.status_registers()
            return None

        bits = [SimData(0, values=False, datatype=DataType.BITS)]
        return SimDevice(
            self.device_id,
            simdata=(
                bits,
                list(bits),
                [SimData(REQUEST_ADDRESS, values=[0, 0, 0], datatype=DataType.REGISTERS)],
                [SimData(STATUS_ADDRESS, values=[0, 0, 0], datatype=DataType.REGISTERS)],
            ),
            action=action,
        )

    def _serve(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        except BaseException as exc:
            self._error = exc
            self._ready.set()
        finally:
            self._loop.close()

    async def _main(self) -> None:
        self._stopped = asyncio.Event()
        server = ModbusSerialServer(
            self._device(),
            port=self.link.device_path,
            baudrate=self.baudrate,
            ignore_missing_devices=True,  # other unit ids on the bus: silence, as on RS-485
        )
        server.context = _OneUnit(server.context, self.device_id)  # type: ignore[assignment]
        await server.serve_forever(background=True)
        self._ready.set()
        try:
            await self._stopped.wait()
        finally:
            await server.shutdown()


class _OneUnit:
    """The server's datastore, answering only our unit id: a request for another id gets no
    reply at all, as on an RS-485 bus (pymodbus 3.16's own lookup answers it with an error)."""

    def __init__(self, core: Any, device_id: int) -> None:
        self._core = core
        self._device_id = device_id

    def device_ids(self) -> list[int]:
        return [self._device_id]

    async def async_getValues(self, device_id: int, *args: Any) -> Any:
        self._check(device_id)
        return await self._core.async_getValues(device_id, *args)

    async def async_setValues(self, device_id: int, *args: Any) -> Any:
        self._check(device_id)
        return await self._core.async_setValues(device_id, *args)

    def _check(self, device_id: int) -> None:
        if device_id != self._device_id:
            raise NoSuchIdException(f"no unit {device_id} on this line")
