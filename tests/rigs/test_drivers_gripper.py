"""The Robotiq 2F-85 driver against an emulated gripper served by pymodbus over Modbus RTU.

The emulator is a real ``ModbusSerialServer`` (RTU framing) on one end of a pair of joined
pseudo-terminals; the driver's ``ModbusSerialClient`` opens the other end, so every request
and reply crosses a serial line as RTU frames with CRCs.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest

from rigs.hardware.config import GripperConfig
from rigs.hardware.emulators import Robotiq2F85Emulator, Robotiq2F85Model
from rigs.hardware.robotiq import (
    GOBJ_AT_REQUEST,
    GOBJ_CONTACT_CLOSING,
    Robotiq2F85,
    RobotiqStatus,
    byte_to_force_n,
    decode_status,
    encode_request,
    force_to_byte,
    speed_to_byte,
)
from schemas.errors import DeviceError

OBJECT_COUNTS = 150


@pytest.fixture
def emulator() -> Iterator[Robotiq2F85Emulator]:
    emu = Robotiq2F85Emulator(Robotiq2F85Model(object_counts=OBJECT_COUNTS, activation_s=0.1))
    emu.start()
    yield emu
    emu.stop()


@pytest.fixture
def gripper(emulator: Robotiq2F85Emulator) -> Iterator[Robotiq2F85]:
    driver = Robotiq2F85(GripperConfig(port=emulator.port, timeout_s=0.1, retries=0))
    driver.connect()
    yield driver
    driver.close()


def _wait_status(gripper: Robotiq2F85, done: object, timeout_s: float = 3.0) -> RobotiqStatus:
    deadline = time.monotonic() + timeout_s
    while True:
        status = gripper.read_status()
        if done(status) or time.monotonic() > deadline:  # type: ignore[operator]
            return status
        time.sleep(0.02)


# -- the register map ------------------------------------------------------------------------------


def test_request_and_status_registers_follow_the_manual_byte_layout() -> None:
    assert encode_request(activate=True, go=True, position=0xAB, speed=0x12, force=0x34) == [
        0x0900,
        0x00AB,
        0x1234,
    ]
    status = decode_status([0xB900, 0x0AFE, 0x9621])  # gOBJ=2, gSTA=3, gGTO, gACT
    assert status == RobotiqStatus(
        activated=True,
        going=True,
        activation=3,
        object_status=2,
        fault=0x0A,
        position_request=0xFE,
        position_counts=0x96,
        current_ma=330.0,
    )
    assert status.object_detected


@pytest.mark.parametrize(
    ("force_n", "byte"), [(20.0, 0), (235.0, 255), (127.5, 128), (0.0, 0), (500.0, 255)]
)
def test_force_maps_20_to_235_n_onto_the_force_byte(force_n: float, byte: int) -> None:
    assert force_to_byte(force_n) == byte


def test_speed_and_force_mappings_round_trip_within_one_step() -> None:
    assert speed_to_byte(0.020) == 0 and speed_to_byte(0.150) == 255
    for force in (25.0, 60.0, 100.0, 200.0):
        assert abs(byte_to_force_n(force_to_byte(force)) - force) <= (235 - 20) / 255 / 2 + 1e-9


def test_position_uses_the_calibrated_counts() -> None:
    driver = Robotiq2F85(GripperConfig(port="unused", open_counts=3, closed_counts=228))
    assert driver.position_to_counts(0.085) == 3
    assert driver.position_to_counts(0.0) == 228
    assert driver.position_to_counts(1.0) == 3  # clamped to the stroke
    assert driver.counts_to_position_m(228) == 0.0
    assert driver.counts_to_position_m(3) == pytest.approx(0.085)
    assert driver.counts_to_position_m(115) == pytest.approx(0.085 * 113 / 225)


# -- against the emulated gripper ------------------------------------------------------------------


def test_connect_activates_a_gripper_in_reset(
    emulator: Robotiq2F85Emulator, gripper: Robotiq2F85
) -> None:
    status = gripper.read_status()
    assert status.activated and status.activation == 3 and status.fault == 0
    assert emulator.model.requests[0] >> 8 == 0x01  # rACT set, rGTO clear


def test_already_active_gripper_is_not_reset_on_connect(emulator: Robotiq2F85Emulator) -> None:
    first = Robotiq2F85(GripperConfig(port=emulator.port, timeout_s=0.1, retries=0))
    first.connect()
    first.command(position_m=0.0, speed_m_s=0.15, force_n=50.0)
    first.close()
    writes_before = list(emulator.model.requests)
    second = Robotiq2F85(GripperConfig(port=emulator.port, timeout_s=0.1, retries=0))
    second.connect()
    try:
        assert emulator.model.requests == writes_before  # no reset: the grip is kept
    finally:
        second.close()


def test_closing_on_an_object_stops_there_and_reports_contact_and_force(
    emulator: Robotiq2F85Emulator, gripper: Robotiq2F85
) -> None:
    gripper.command(position_m=0.0, speed_m_s=0.15, force_n=100.0)
    assert emulator.model.force == force_to_byte(100.0)
    status = _wait_status(gripper, lambda s: s.object_status != 0)
    assert status.object_status == GOBJ_CONTACT_CLOSING
    assert status.position_counts == OBJECT_COUNTS
    assert status.current_ma > 0
    state = gripper.state_message(status, capture_time_ns=123)
    assert state.object_detected and state.capture_time_ns == 123
    assert state.force_n == pytest.approx(100.0, abs=0.5)
    assert state.position_m == pytest.approx(0.085 * (255 - OBJECT_COUNTS) / 255)


def test_open_releases_to_the_full_stroke(
    emulator: Robotiq2F85Emulator, gripper: Robotiq2F85
) -> None:
    gripper.command(position_m=0.0, speed_m_s=0.15, force_n=50.0)
    _wait_status(gripper, lambda s: s.object_status != 0)
    gripper.open()
    status = _wait_status(gripper, lambda s: s.object_status == GOBJ_AT_REQUEST)
    assert status.position_counts == 0 and not status.object_detected
    assert gripper.state_message(status, capture_time_ns=0).force_n == 0.0


def test_commanded_force_is_capped_at_max_force(emulator: Robotiq2F85Emulator) -> None:
    driver = Robotiq2F85(
        GripperConfig(port=emulator.port, timeout_s=0.1, retries=0, max_force_n=60.0)
    )
    driver.connect()
    try:
        driver.command(position_m=0.0, speed_m_s=0.05, force_n=200.0)
        assert emulator.model.force == force_to_byte(60.0)
    finally:
        driver.close()


def test_unplugged_gripper_is_a_device_error_naming_it(
    emulator: Robotiq2F85Emulator, gripper: Robotiq2F85
) -> None:
    emulator.unplug()
    with pytest.raises(DeviceError, match=r"gripper \(Robotiq 2F-85, unit 9 on .*\): no answer"):
        gripper.read_status()
    with pytest.raises(DeviceError, match=r"no answer to a request write"):
        gripper.open()


def _rtu(frame: bytes) -> bytes:
    """A Modbus RTU frame with its CRC (low byte first), written here from the standard's
    polynomial (0xA001, initial 0xFFFF) rather than taken from the library under test."""
    crc = 0xFFFF
    for byte in frame:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return frame + bytes([crc & 0xFF, crc >> 8])


def test_a_late_answer_is_not_taken_for_the_next_one(
    emulator: Robotiq2F85Emulator, gripper: Robotiq2F85
) -> None:
    """An answer that arrives after its request timed out sits in the port; RTU frames carry no
    transaction id, so without care it is read as the answer to the next request, and every
    answer after it comes one request late. (pymodbus discards what is waiting before it sends
    a request; this holds the driver to it.)"""
    now = gripper.read_status()
    # a status answer from long ago (the fingers at count 77), then a write's acknowledgement
    stale_status = _rtu(bytes([9, 0x04, 6, 0x31, 0x00, 0x00, 77, 0x00, 0x00]))
    emulator.link.to_host(stale_status + _rtu(bytes([9, 0x10, 0x03, 0xE8, 0x00, 0x03])))
    time.sleep(0.05)  # both are in the port before the next request goes out
    got = gripper.read_status()
    assert got.position_counts == now.position_counts != 77
    gripper.command(position_m=0.0, speed_m_s=0.05, force_n=40.0)
    closed = _wait_status(gripper, lambda s: s.object_detected == GOBJ_CONTACT_CLOSING)
    assert closed.position_counts == OBJECT_COUNTS  # answers in step with their requests


def test_an_answer_of_another_request_is_a_failed_read_not_a_status(
    emulator: Robotiq2F85Emulator, gripper: Robotiq2F85
) -> None:
    """A late answer that arrives while the driver waits for its own (here: a write's
    acknowledgement, the real answer never coming) is refused, not decoded as a status."""
    emulator.unplug()
    late = threading.Timer(
        0.02, emulator.link.to_host, args=(_rtu(bytes([9, 0x10, 0x03, 0xE8, 0x00, 0x03])),)
    )
    late.start()
    with pytest.raises(DeviceError, match=r"does not fit the status read \(function 16, 0 reg"):
        gripper.read_status()
    late.join()
    # and a status answer arriving while a command waits for its acknowledgement
    status = _rtu(bytes([9, 0x04, 6, 0x31, 0x00, 0x00, 77, 0x00, 0x00]))
    late = threading.Timer(0.02, emulator.link.to_host, args=(status,))
    late.start()
    with pytest.raises(DeviceError, match=r"does not fit the request write \(function 4\)"):
        gripper.open()
    late.join()


def test_wrong_unit_id_fails_connect_with_a_hint(emulator: Robotiq2F85Emulator) -> None:
    driver = Robotiq2F85(GripperConfig(port=emulator.port, device_id=5, timeout_s=0.1, retries=0))
    with pytest.raises(DeviceError, match=r"unit 5 .*check device_id, baudrate and 24 V"):
        driver.connect()
    driver.close()


def test_gripper_stuck_in_activation_times_out() -> None:
    emu = Robotiq2F85Emulator(Robotiq2F85Model(activation_s=60.0)).start()
    try:
        driver = Robotiq2F85(
            GripperConfig(port=emu.port, timeout_s=0.1, retries=0, activate_timeout_s=0.3)
        )
        with pytest.raises(DeviceError, match=r"not active 0.3 s after activation \(gSTA = 1\)"):
            driver.connect()
        driver.close()
    finally:
        emu.stop()
