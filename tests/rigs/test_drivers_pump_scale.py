"""The pump's line protocol and the balance, against emulated controllers on pseudo-terminals."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from rigs.hardware.config import PumpConfig, ScaleConfig
from rigs.hardware.emulators import PtyDevice, PumpEmulator, ScaleEmulator
from rigs.hardware.pump import SerialPump
from rigs.hardware.scale import SerialScale
from schemas.errors import ConfigError, DeviceError
from schemas.vt_liquid_pb2 import PumpState


@pytest.fixture
def pty() -> Iterator[PtyDevice]:
    device = PtyDevice()
    yield device
    device.close()


@pytest.fixture
def pump_emulator(pty: PtyDevice) -> Iterator[PumpEmulator]:
    emu = PumpEmulator(pty, max_flow_ml_s=20.0)
    yield emu
    emu.stop()


def _pump(pty: PtyDevice, **kwargs: float) -> SerialPump:
    return SerialPump(PumpConfig(port=pty.path, timeout_s=0.3, **kwargs))  # type: ignore[arg-type]


def test_connect_identifies_switches_off_and_sets_the_default_flow(
    pty: PtyDevice, pump_emulator: PumpEmulator
) -> None:
    pump = _pump(pty, default_flow_ml_s=4.0)
    pump.connect()
    try:
        assert pump.identity == "VTPUMP 1.0"
        assert pump_emulator.requests == ["ID", "OFF", "FLOW 4.00"]
        assert not pump_emulator.on and pump_emulator.flow_ml_s == 4.0
    finally:
        pump.close()


def test_set_sends_flow_before_on_and_reports_each_change(
    pty: PtyDevice, pump_emulator: PumpEmulator
) -> None:
    changes: list[PumpState] = []
    pump = SerialPump(PumpConfig(port=pty.path, timeout_s=0.3), on_change=changes.append)
    pump.connect()
    try:
        pump.set(on=True, flow_ml_s=7.5)
        assert pump_emulator.on and pump_emulator.flow_ml_s == 7.5
        assert pump_emulator.requests[-2:] == ["FLOW 7.50", "ON"]
        pump.set(on=True)  # no change: nothing sent, nothing reported
        assert pump_emulator.requests[-1] == "ON" and len(changes) == 1
        pump.set(on=False, source="pump_controller")
        assert not pump_emulator.on
        assert [(c.on, c.commanded_flow_ml_s, c.source) for c in changes] == [
            (True, 7.5, "protocol"),
            (False, 7.5, "pump_controller"),
        ]
        assert pump.request("STATE") == "OFF 7.50"
    finally:
        pump.close()
    assert pump_emulator.requests[-1] == "OFF"  # close always switches off


def test_firmware_log_lines_are_skipped(pty: PtyDevice, pump_emulator: PumpEmulator) -> None:
    pump_emulator.banner = "motor temperature 31 C"
    pump = _pump(pty)
    pump.connect()
    try:
        pump.set(on=True)
        assert pump_emulator.on
    finally:
        pump.close()


def test_flow_outside_the_configured_range_is_refused_before_sending(
    pty: PtyDevice, pump_emulator: PumpEmulator
) -> None:
    pump = _pump(pty, max_flow_ml_s=10.0)
    pump.connect()
    try:
        with pytest.raises(ConfigError, match=r"pump flow 12 ml/s outside 0..10"):
            pump.set(on=True, flow_ml_s=12.0)
        assert "FLOW 12.00" not in pump_emulator.requests and not pump_emulator.on
    finally:
        pump.close()


def test_err_reply_is_a_device_error_with_the_pump_text(
    pty: PtyDevice, pump_emulator: PumpEmulator
) -> None:
    pump_emulator.max_flow_ml_s = 5.0  # the controller's own limit is lower than the config's
    pump = _pump(pty, max_flow_ml_s=20.0)
    pump.connect()
    try:
        with pytest.raises(
            DeviceError, match=r"refused 'FLOW 8.00': RANGE flow 8.00 outside 0..5.00"
        ):
            pump.set(on=True, flow_ml_s=8.0)
        assert not pump_emulator.on  # never switched on at a rate it refused
    finally:
        pump.close()


def test_no_answer_is_a_device_error_after_the_timeout(
    pty: PtyDevice, pump_emulator: PumpEmulator
) -> None:
    pump = _pump(pty)
    pump.connect()
    pump_emulator.silent = True
    try:
        started = time.monotonic()
        with pytest.raises(
            DeviceError, match=rf"pump on {pty.path}: no answer to 'ON' within 0.3 s"
        ):
            pump.set(on=True)
        assert 0.25 < time.monotonic() - started < 1.5
    finally:
        pump.close()


def test_unplugged_pump_is_a_device_error(pty: PtyDevice, pump_emulator: PumpEmulator) -> None:
    pump = _pump(pty)
    pump.connect()
    try:
        pty.unplug()
        with pytest.raises(DeviceError, match=r"pump on .*: (port lost|no answer)"):
            pump.set(on=True)
    finally:
        pump.close()  # still releases the port, without raising


def test_pump_that_never_answers_fails_connect() -> None:
    port = PtyDevice()
    try:
        pump = SerialPump(PumpConfig(port=port.path, timeout_s=0.1))
        with pytest.raises(DeviceError, match=r"no answer to 'ID'"):
            pump.connect()
    finally:
        port.close()


# -- balance ---------------------------------------------------------------------------------------


@contextmanager
def _scale(
    pty: PtyDevice, *, grams: float, unstable_replies: int = 0, **config: float
) -> Iterator[tuple[SerialScale, ScaleEmulator]]:
    """A connected balance driver and its emulator on ``pty``; both stopped on exit."""
    emu = ScaleEmulator(pty, grams=grams, unstable_replies=unstable_replies)
    scale = SerialScale(ScaleConfig(port=pty.path, **config))  # type: ignore[arg-type]
    scale.connect()
    try:
        yield scale, emu
    finally:
        scale.close()
        emu.stop()


def test_scale_waits_for_a_stable_reading_and_converts_to_volume(pty: PtyDevice) -> None:
    with _scale(pty, grams=123.45, unstable_replies=2, tare_g=23.45, timeout_s=0.3) as (scale, emu):
        grams = scale.read_g()
        assert grams == pytest.approx(123.45)
        assert scale.volume_ml(grams) == pytest.approx(100.0)
        assert emu.requests == ["Q", "Q", "Q"]


def test_scale_refuses_other_units_and_reports_silence(pty: PtyDevice) -> None:
    with _scale(pty, grams=5.0, timeout_s=0.2) as (scale, emu):
        emu.unit = "oz"
        with pytest.raises(DeviceError, match=r"reports in 'oz'; set the balance to grams"):
            scale.read_g()
        emu.silent = True
        with pytest.raises(DeviceError, match=r"scale on .*: no answer to 'Q' within 0.2 s"):
            scale.read_g()


def test_scale_that_never_settles_times_out(pty: PtyDevice) -> None:
    with _scale(pty, grams=50.0, unstable_replies=1000, timeout_s=0.2, settle_timeout_s=0.3) as (
        scale,
        _emu,
    ):
        with pytest.raises(DeviceError, match=r"no stable reading within 0.3 s \(last 50 g, US\)"):
            scale.read_g()
        assert scale.read_any_g() == pytest.approx(50.0)
