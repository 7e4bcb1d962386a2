"""The hardware rig built from a TOML config whose devices are emulated: a video file as the
camera, the skin, pump and balance on pseudo-terminals, the gripper on a pymodbus RTU server."""

from __future__ import annotations

import itertools
import sys
import time
from typing import Any

import cv2
import numpy as np
import pytest
import serial
from google.protobuf.message import Message

from rigs.hardware import HardwareRig
from rigs.hardware.config import load_rig_config
from rigs.rig import TrialSpec
from schemas.errors import DeviceError
from schemas.topics import CAMERA, GRIPPER_STATE, PUMP_STATE, TACTILE
from tests.support.hardware import EmulatedBench

Sample = tuple[str, int, int, Message]


def _by_topic(samples: list[Sample]) -> dict[str, list[Sample]]:
    out: dict[str, list[Sample]] = {}
    for sample in samples:
        out.setdefault(sample[0], []).append(sample)
    return out


def _message_time_ns(msg: Any) -> int:
    if hasattr(msg, "timestamp"):
        return int(msg.timestamp.ToNanoseconds())
    return int(msg.capture_time_ns)


def _released(path: str) -> bool:
    """Whether a port can be opened exclusively again (the rig let go of it)."""
    try:
        serial.Serial(path, exclusive=True).close()
    except serial.SerialException:
        return False
    return True


@pytest.mark.slow
def test_rig_records_every_stream_with_device_timestamps(emulated_bench: EmulatedBench) -> None:
    rig = HardwareRig(load_rig_config(emulated_bench.config))
    samples: list[Sample] = []
    rig.subscribe(lambda *sample: samples.append(sample))
    with rig:
        wall_before_ns = time.time_ns()
        meta = rig.begin_trial(TrialSpec(trial_id="t1"))
        assert meta["container"] == "test cup"
        assert meta["premeasured_volume_source"] == "scale"
        assert meta["premeasured_volume_ml"] == pytest.approx(100.0)
        assert meta["rig_config"]["tactile"]["port"] == emulated_bench.skin_port.path
        assert meta["rig_config"]["devices"]["camera"]["source_kind"] == "file"
        rig.gripper.command(position_m=0.0, speed_m_s=0.15, force_n=80.0)
        assert rig.pump is not None
        rig.pump.set(on=True, flow_ml_s=3.0)
        got = rig.wait_for(TACTILE, timeout_s=1.0)
        assert got is not None and got[0] >= wall_before_ns
        rig.wait(2.0)
        rig.pump.set(on=False)
        outcome = rig.end_trial()
        wall_after_ns = time.time_ns()
        assert emulated_bench.pump.on is False

        # a second trial on the same connection starts fresh streams
        second = rig.begin_trial(TrialSpec(trial_id="t2", volume_ml=42.0))
        assert second["premeasured_volume_ml"] == 42.0
        assert rig.wait_for(CAMERA, timeout_s=1.0) is not None
        rig.end_trial()
    assert "rtde_control" not in sys.modules  # no [arm]: ur_rtde never imported

    first_trial = [s for s in samples if s[1] <= wall_after_ns]
    topics = _by_topic(first_trial)
    # nominal over ~2.1 s: 63 frames, 42 tactile frames, 21 gripper polls
    assert len(topics[CAMERA]) >= 40
    assert len(topics[TACTILE]) >= 25
    assert len(topics[GRIPPER_STATE]) >= 12
    for topic, items in topics.items():
        log_times = [s[1] for s in items]
        assert log_times == sorted(log_times), topic
        assert wall_before_ns <= log_times[0] and log_times[-1] <= wall_after_ns
        for _, log_ns, publish_ns, msg in items:
            assert publish_ns <= log_ns
            assert _message_time_ns(msg) == publish_ns

    image = topics[CAMERA][-1][3]
    decoded = cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_COLOR)
    assert decoded is not None
    assert decoded.shape == (120, 160, 3) and image.format == "jpeg"

    tactile = [s[3] for s in topics[TACTILE]]
    sequences = [m.sequence for m in tactile]
    assert sequences == list(range(1, len(tactile) + 1))
    sent = np.array(emulated_bench.skin.sent, np.float32)
    last = np.array(tactile[-1].flux_ut, np.float32)
    assert any(np.array_equal(last, row) for row in sent)

    gripper = [s[3] for s in topics[GRIPPER_STATE]]
    held = [m for m in gripper if m.object_detected]
    assert held and held[-1].force_n == pytest.approx(80.0, abs=0.5)

    pump = [(m.on, m.commanded_flow_ml_s) for _, _, _, m in topics[PUMP_STATE]]
    assert pump == [(False, 5.0), (True, 3.0), (False, 3.0)]

    assert outcome["counts"][CAMERA] == len(topics[CAMERA])
    assert outcome["bad_frames"] == {TACTILE: 0}
    assert set(outcome["drops"]) == {CAMERA, TACTILE, GRIPPER_STATE}
    assert outcome["final_measured_volume_ml"] == pytest.approx(100.0)
    assert "fault" not in outcome
    for path in (
        emulated_bench.skin_port.path,
        emulated_bench.pump_port.path,
        emulated_bench.scale_port.path,
    ):
        assert _released(path)


def test_unplugged_skin_ends_the_trial_from_the_next_wait(emulated_bench: EmulatedBench) -> None:
    rig = HardwareRig(load_rig_config(emulated_bench.config))
    with rig:
        rig.begin_trial(TrialSpec(trial_id="t1"))
        rig.wait(0.2)
        emulated_bench.skin.unplug()
        started = time.monotonic()
        with pytest.raises(DeviceError, match=rf"tactile skin on {emulated_bench.skin_port.path}"):
            rig.wait(5.0)
        assert time.monotonic() - started < 1.0
        with pytest.raises(DeviceError, match=r"tactile skin"):  # and stays raised
            rig.wait_for(CAMERA, timeout_s=1.0)
        outcome = rig.end_trial()
        assert "tactile skin" in outcome["fault"]
    assert emulated_bench.pump.requests[-1] == "OFF"


def test_silent_skin_is_caught_by_the_watchdog(emulated_bench: EmulatedBench) -> None:
    rig = HardwareRig(load_rig_config(emulated_bench.config))
    with rig:
        rig.begin_trial(TrialSpec(trial_id="t1"))
        emulated_bench.skin.stop()  # the port stays open, frames just stop coming
        with pytest.raises(DeviceError, match=r"tactile skin on .*: no sample for 0.[5-9] s"):
            rig.wait(3.0)
        rig.end_trial()


def test_vanished_gripper_ends_the_trial_naming_it(emulated_bench: EmulatedBench) -> None:
    rig = HardwareRig(load_rig_config(emulated_bench.config))
    with rig:
        rig.begin_trial(TrialSpec(trial_id="t1"))
        emulated_bench.gripper.unplug()
        with pytest.raises(
            DeviceError, match=r"gripper \(Robotiq 2F-85.*2 state polls in a row failed"
        ):
            rig.wait(3.0)
        rig.end_trial()


def test_failed_connect_releases_the_devices_already_opened(emulated_bench: EmulatedBench) -> None:
    config = emulated_bench.write_config(pump='port = "/dev/vt-no-such-pump"')
    rig = HardwareRig(load_rig_config(config))
    with pytest.raises(DeviceError, match=r"pump on /dev/vt-no-such-pump: cannot open serial port"):
        rig.connect()
    assert _released(emulated_bench.skin_port.path) and _released(emulated_bench.scale_port.path)
    rig.disconnect()  # after a failed connect, and twice: harmless
    rig.disconnect()


def test_configured_arm_without_ur_rtde_fails_connect_clearly(
    emulated_bench: EmulatedBench,
) -> None:
    emulated_bench.extra.append('[arm]\nhost = "192.0.2.1"\n')
    rig = HardwareRig(load_rig_config(emulated_bench.write_config()))
    if "rtde_control" in sys.modules:
        pytest.skip("ur_rtde is importable here")
    with pytest.raises(DeviceError, match=r"arm: the ur_rtde package is not installed"):
        rig.connect()
    assert _released(emulated_bench.skin_port.path)


def test_begin_trial_needs_connect(emulated_bench: EmulatedBench) -> None:
    rig = HardwareRig(load_rig_config(emulated_bench.config))
    with pytest.raises(DeviceError, match=r"before connect"):
        rig.begin_trial(TrialSpec(trial_id="t1"))


def test_serial_garbage_mid_trial_is_counted_and_shows_as_sequence_gaps(
    emulated_bench: EmulatedBench,
) -> None:
    rig = HardwareRig(load_rig_config(emulated_bench.config))
    frames: list[Any] = []
    rig.subscribe(lambda topic, _log, _pub, msg: frames.append(msg) if topic == TACTILE else None)
    with rig:
        rig.begin_trial(TrialSpec(trial_id="t1"))
        rig.wait(0.2)
        emulated_bench.skin.inject(b"\x00\x01line noise\x7f")
        rig.wait(0.2)
        damaged = bytearray(emulated_bench.skin.encode(tuple(float(c) for c in range(27))))
        damaged[50] ^= 0x40
        emulated_bench.skin.inject(bytes(damaged))
        rig.wait(0.3)
        outcome = rig.end_trial()
    assert outcome["bad_frames"] == {TACTILE: 2}
    assert outcome["drops"][TACTILE] == 2
    sequences = [m.sequence for m in frames]
    gaps = sum(b - a - 1 for a, b in itertools.pairwise(sequences))
    assert gaps == 2
    assert len(frames) >= 10
