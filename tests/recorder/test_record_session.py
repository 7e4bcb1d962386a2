"""The recording session and the trial protocol against the simulated rig: drops counted, the
closed-loop fill hook, stop requests, device faults, refusal before a trial starts."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from google.protobuf.message import Message

from recorder.protocol import (
    ProtocolConfig,
    ProtocolResult,
    StopSignal,
    fill_bound_ml,
    fill_safety_limit_ml,
    set_pump,
)
from recorder.session import RecordingConfig, record_trial, trial_metadata
from rigs.rig import Rig, TrialSpec
from rigs.sim import SimConfig, SimRig
from schemas import topics as T
from schemas.errors import DeviceError, OutputExistsError
from schemas.log import open_log
from schemas.messages import PumpState, TactileFrame, TrialEvent
from schemas.tactile import BASELINE_PHASE, MIN_BASELINE_FRAMES, pre_contact_baseline


@pytest.fixture
def rig() -> Iterator[SimRig]:
    r = SimRig()
    r.connect()
    yield r
    r.disconnect()


def _spec(**kw: Any) -> TrialSpec:
    return TrialSpec(trial_id=kw.pop("trial_id", "trial_0000"), seed=kw.pop("seed", 11), **kw)


class _Count:
    """A sink counting what the rig published, per topic."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}

    def __call__(self, topic: str, log_time_ns: int, publish_time_ns: int, msg: Message) -> None:
        self.counts[topic] = self.counts.get(topic, 0) + 1


def test_hardware_style_queue_drops_and_counts_instead_of_blocking(
    rig: SimRig, tmp_path: Path
) -> None:
    published = _Count()
    # A disk that takes 2 ms per message, a queue of 8: the rig must never wait for it.
    result = record_trial(
        rig,
        _spec(hold_s=1.0),
        tmp_path / "t.mcap",
        config=RecordingConfig(blocking=False, queue_size=8),
        observers=[published],
        on_written=lambda topic, t: time.sleep(0.002),
    )
    assert result.status == "complete"
    drops = result.outcome.drops
    assert sum(drops.values()) > 0
    for topic, n in published.counts.items():
        assert result.outcome.counts.get(topic, 0) + drops.get(topic, 0) == n, topic
    log = open_log(result.path)
    assert log.outcome is not None and log.outcome.drops == drops
    assert log.counts() == result.outcome.counts


def test_blocking_queue_for_the_simulator_loses_nothing(rig: SimRig, tmp_path: Path) -> None:
    published = _Count()
    result = record_trial(
        rig,
        _spec(hold_s=1.0),
        tmp_path / "t.mcap",
        config=RecordingConfig(queue_size=8),
        observers=[published],
        on_written=lambda topic, t: time.sleep(0.0005),
    )
    assert not result.outcome.drops
    assert result.outcome.counts == published.counts


def test_fill_controller_sees_every_tactile_frame_and_reaches_the_pump_at_once(
    rig: SimRig, tmp_path: Path
) -> None:
    target_ml = 25.0
    calls: list[int] = []

    def controller(r: Rig, log_time_ns: int, frame: TactileFrame) -> bool:
        calls.append(log_time_ns)
        assert isinstance(frame, TactileFrame) and len(frame.flux_ut) == 27
        if len(calls) == 3:
            set_pump(r, on=True, flow_ml_s=8.0, source="pump_controller")
        done = (r.ground_truth_ml() or 0.0) >= target_ml
        if done:
            set_pump(r, on=False, source="pump_controller")
        return done

    spec = _spec(scenario="fill", volume_ml=0.0, target_ml=target_ml, flow_ml_s=5.0, hold_s=0.5)
    result = record_trial(rig, spec, tmp_path / "fill.mcap", fill_controller=controller)
    assert result.status == "complete" and result.protocol is not None
    assert result.protocol.fill_stop == "controller"
    log = open_log(result.path)
    fill_at = next(t for p, t in result.protocol.phases if p == "fill")
    hold_at = next(t for p, t in result.protocol.phases if p == "hold")
    frames = [m.log_time_ns for m in log.messages([T.TACTILE])]
    during = [t for t in frames if fill_at < t <= calls[-1]]
    assert calls == during, "called once per tactile frame of the fill, in order, none skipped"
    assert calls[-1] <= hold_at and len(calls) > 20
    pumps = [(m.log_time_ns, m.message) for m in log.messages([T.PUMP_STATE])]
    assert any(p.source == "pump_controller" and p.commanded_flow_ml_s == 8.0 for _, p in pumps)
    off = [t for t, p in pumps if not p.on and p.source == "pump_controller"]
    # The command reached the pump at the log time of the frame it answered.
    assert off and off[0] == calls[-1]
    assert log.outcome is not None
    # Stopped on the ground truth; water still in the tube lands after the pump stops.
    assert log.outcome.final_measured_volume_ml is not None
    assert target_ml <= log.outcome.final_measured_volume_ml < target_ml + 10.0


def test_a_controller_that_never_finishes_is_stopped_at_the_pumps_bound(
    rig: SimRig, tmp_path: Path
) -> None:
    spec = _spec(scenario="fill", volume_ml=100.0, target_ml=120.0, flow_ml_s=20.0, hold_s=0.0)
    result = record_trial(rig, spec, tmp_path / "f.mcap", fill_controller=lambda r, t, f: False)
    assert result.protocol is not None and result.protocol.fill_stop == "volume_limit"
    assert rig.pump is not None
    tolerance = rig.pump.calibration_tolerance_frac
    # the fixed limit: 150 ml x (1 + 4 x the simulated pump's 3 % calibration spread)
    assert fill_safety_limit_ml(150.0, tolerance) == pytest.approx(168.0)
    # the bound relative to the target is lower here: 20 ml to go, times 1.12
    bound = fill_bound_ml(120.0, 100.0, tolerance)
    assert bound == pytest.approx(22.4)
    assert result.protocol.pumped_ml == pytest.approx(bound, abs=20.0 * 0.1 + 0.01)
    assert "delivered its bound" in result.protocol.fill_stop_reason
    log = open_log(result.path)
    notes = [
        m.message.text for m in log.messages([T.EVENTS]) if m.message.kind == TrialEvent.ANNOTATION
    ]
    assert any("delivered its bound" in n for n in notes)
    assert log.outcome is not None and log.outcome.status == "complete"
    assert "delivered its bound" in log.outcome.reason
    pumps = [m.message for m in log.messages([T.PUMP_STATE])]
    assert isinstance(pumps[-1], PumpState) and not pumps[-1].on


def test_a_pump_that_delivers_less_than_commanded_still_fills_to_a_target_near_the_top(
    tmp_path: Path,
) -> None:
    """The safety limit counts the commanded volume: with a pump delivering 12-30 % less
    than it is told, inside its stated tolerance (a simulated rig with a 10 % calibration spread,
    so a 40 % tolerance, and a seed drawn so), a controller that stops on the cup's true volume
    reaches 145 ml from 100 before the limit, which a limit at the labelled range alone (50 ml
    commanded, at most 44 ml delivered) would have stopped short."""
    cfg = SimConfig()
    cfg = dataclasses.replace(cfg, pump=dataclasses.replace(cfg.pump, calibration_sd_frac=0.1))
    r = SimRig(cfg, camera=False)
    r.connect()
    try:
        seed = next(
            s for s in range(50) if 0.70 < r.begin_trial(_spec(seed=s))["pump_calibration"] < 0.88
        )
        r.end_trial()
        target_ml = 145.0

        def controller(rig: Rig, log_time_ns: int, frame: TactileFrame) -> bool:
            done = (rig.ground_truth_ml() or 0.0) >= target_ml
            if done:
                set_pump(rig, on=False, source="pump_controller")
            return done

        spec = _spec(
            scenario="fill", volume_ml=100.0, target_ml=target_ml, flow_ml_s=15.0, hold_s=0.0,
            seed=seed,
        )  # fmt: skip
        result = record_trial(r, spec, tmp_path / "f.mcap", fill_controller=controller)
    finally:
        r.disconnect()
    assert result.protocol is not None and result.protocol.fill_stop == "controller"
    assert 150.0 - 100.0 < result.protocol.pumped_ml < fill_safety_limit_ml(150.0, 0.4) - 100
    assert _final_ml(result.path) >= target_ml


def _final_ml(path: Path) -> float:
    log = open_log(path)
    assert log.outcome is not None and log.outcome.final_measured_volume_ml is not None
    return float(log.outcome.final_measured_volume_ml)


def test_a_stop_request_closes_the_trial_as_interrupted(rig: SimRig, tmp_path: Path) -> None:
    stop = StopSignal()
    start: list[int] = []

    def observer(topic: str, t: int, p: int, msg: Message) -> None:
        start.append(t) if not start else None
        if t - start[0] > 1_500_000_000:
            stop.request("interrupted", "operator stop")

    result = record_trial(
        rig, _spec(hold_s=5.0), tmp_path / "s.mcap", stop=stop, observers=[observer]
    )
    assert result.status == "interrupted"
    log = open_log(result.path)
    assert log.status == "interrupted" and log.outcome is not None
    assert log.outcome.reason == "operator stop"
    events = [m.message for m in log.messages([T.EVENTS])]
    assert events[-1].kind == TrialEvent.INTERRUPTED
    assert "done" not in [e.phase for e in events]
    assert (log.end_time_ns - log.start_time_ns) / 1e9 < 2.0


def test_a_device_fault_ends_the_trial_incomplete_with_a_fault_event(
    rig: SimRig, tmp_path: Path
) -> None:
    def protocol(r: Rig, spec: TrialSpec, **_: Any) -> ProtocolResult:
        r.wait(1.0)
        raise DeviceError("camera: no frame for 2 s (unplugged?)")

    result = record_trial(rig, _spec(), tmp_path / "d.mcap", protocol=protocol)
    assert result.status == "incomplete" and isinstance(result.error, DeviceError)
    assert "camera: no frame" in result.message() and str(result.path) in result.message()
    log = open_log(result.path)
    assert log.status == "incomplete" and "camera" in log.outcome.reason  # type: ignore[union-attr]
    faults = [m.message for m in log.messages([T.EVENTS]) if m.message.kind == TrialEvent.FAULT]
    assert len(faults) == 1 and "camera" in faults[0].text


def test_an_existing_log_is_refused_before_the_trial_starts(rig: SimRig, tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    path.write_bytes(b"an earlier trial")
    with pytest.raises(OutputExistsError):
        record_trial(rig, _spec(), path)
    assert path.read_bytes() == b"an earlier trial"
    assert not list(tmp_path.glob(".*")), "no partial or reserve file left behind"
    # The rig is left ready for the next trial.
    assert record_trial(rig, _spec(hold_s=0.5), tmp_path / "u.mcap").status == "complete"


def _approach_frames(path: Path) -> tuple[int, int, list[tuple[int, list[float]]]]:
    """(approach time, close time, tactile frames logged from the first before the second)."""
    log = open_log(path)
    phases = {
        m.message.phase: m.log_time_ns
        for m in log.messages([T.EVENTS])
        if m.message.kind == TrialEvent.PHASE
    }
    start, close = phases[BASELINE_PHASE], phases["close"]
    frames = [
        (m.log_time_ns, list(m.message.flux_ut))
        for m in log.messages([T.TACTILE])
        if start <= m.log_time_ns < close
    ]
    return start, close, frames


class _Contact:
    """A sink noting, at every tactile frame before the close command, whether the jaws touch."""

    def __init__(self, rig: SimRig) -> None:
        self.rig = rig
        self.closing = False
        self.touching: list[bool] = []

    def __call__(self, topic: str, log_time_ns: int, publish_time_ns: int, msg: Message) -> None:
        if topic == T.EVENTS and msg.kind == TrialEvent.PHASE and msg.phase == "close":
            self.closing = True
        elif topic == T.TACTILE and not self.closing:
            world = self.rig.world
            assert world is not None
            loads = (world.force_n, world.creep_normal_n, world.creep_shear_x_n)
            self.touching.append(any(v != 0.0 for v in loads) or world.gripper.q_mm < 80.0)


def test_the_approach_logs_the_skin_baseline_with_the_fingers_apart(
    rig: SimRig, tmp_path: Path
) -> None:
    contact = _Contact(rig)
    result = record_trial(rig, _spec(hold_s=0.5), tmp_path / "b.mcap", observers=[contact])
    assert result.status == "complete"
    start, close, frames = _approach_frames(result.path)
    assert len(frames) >= MIN_BASELINE_FRAMES == ProtocolConfig().baseline_frames
    assert (close - start) / 1e9 == pytest.approx(ProtocolConfig().approach_s)
    assert len(contact.touching) >= MIN_BASELINE_FRAMES and not any(contact.touching)
    baseline = pre_contact_baseline(np.array([f for _t, f in frames]))
    assert np.all(np.isfinite(baseline))
    # Open jaws, nothing touching: the skin reads its rest field, the gripper no force.
    grip = [m.message for m in open_log(result.path).messages([T.GRIPPER_STATE])]
    approach = [g for g in grip if g.capture_time_ns < close]
    assert approach and all(g.force_n == 0.0 and not g.object_detected for g in approach)


def test_a_slow_skin_lengthens_the_approach_until_the_baseline_is_in(tmp_path: Path) -> None:
    rig = SimRig(SimConfig.from_dict({"skin": {"rate_hz": 4.0}}))  # a frame every 250 ms
    rig.connect()
    contact = _Contact(rig)
    result = record_trial(rig, _spec(hold_s=0.5), tmp_path / "s.mcap", observers=[contact])
    assert result.status == "complete"
    start, close, frames = _approach_frames(result.path)
    assert len(frames) == MIN_BASELINE_FRAMES  # frames at 0, 0.25, ..., 1.0 s
    assert frames[-1][0] < close and (close - start) / 1e9 < 1.0 + 0.01
    assert not any(contact.touching)


class _SilentSkinRig(SimRig):
    """A simulated rig whose skin publishes nothing (a sensor that never starts streaming)."""

    def _emit(
        self, name: str, t_ns: int, msg: Message, topic: str | None, hit: tuple[int, Message] | None
    ) -> tuple[int, Message] | None:
        return hit if name == T.TACTILE else super()._emit(name, t_ns, msg, topic, hit)


def test_a_skin_that_sends_nothing_fails_the_approach_with_a_device_error(tmp_path: Path) -> None:
    rig = _SilentSkinRig()
    rig.connect()
    result = record_trial(rig, _spec(), tmp_path / "q.mcap")
    assert result.status == "incomplete" and isinstance(result.error, DeviceError)
    message = result.message()
    assert "tactile sensor: 0 of 5 frames within 3 s of opening the gripper" in message
    log = open_log(result.path)
    assert log.counts().get(T.TACTILE, 0) == 0
    phases = [
        m.message.phase for m in log.messages([T.EVENTS]) if m.message.kind == TrialEvent.PHASE
    ]
    assert phases == [BASELINE_PHASE], "the gripper never closed"
    assert (log.end_time_ns - log.start_time_ns) / 1e9 == pytest.approx(3.0, abs=0.01)


def test_the_camera_region_goes_into_every_trials_metadata(rig: SimRig, tmp_path: Path) -> None:
    result = record_trial(rig, _spec(hold_s=0.2), tmp_path / "r.mcap")
    meta = open_log(result.path).metadata
    assert meta.camera_roi_px == rig.camera_roi_px and len(meta.camera_roi_px) == 4
    assert "camera_roi_px" not in meta.rig_config["trial"]
    # A hardware rig: from its config's [camera] roi_px when there is one, else None.
    spec = _spec()
    hw = {"rig_config": {"camera": {"source": 0, "roi_px": [1, 2, 30, 40]}}, "seeds": {}}
    assert trial_metadata(rig, spec, hw).camera_roi_px == [1, 2, 30, 40]
    assert (
        trial_metadata(rig, spec, {"rig_config": {"camera": {"source": 0}}}).camera_roi_px is None
    )
