"""What any :class:`rigs.rig.Rig` must do, asserted the same way on every rig kind.

Each entry of :data:`RIGS` builds one connected rig in a folder: the simulator, and the
hardware rig on emulated devices (tests/support/hardware.py). A new rig is checked by adding
one entry. The assertions are those the recorder and the protocol rely on: the topics of
:mod:`schemas.topics` with their registered message types, log time that never goes backwards,
``wait``/``wait_for`` moving time on, the gripper closing on the cup and opening, the pump
publishing its state, the trial info and outcome, and a rig that falls silent when closed.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from google.protobuf.message import Message

from recorder.protocol import ProtocolResult, fill_safety_limit_ml, run_trial
from rigs.factory import make_rig
from rigs.rig import Rig, TrialSpec
from schemas import topics
from schemas.messages import GripperState, PumpState, TactileFrame, TrialEvent
from tests.support.hardware import start_emulated_bench

Sample = tuple[str, int, int, Message]


@contextmanager
def _sim_rig(_folder: Path) -> Iterator[Rig]:
    with make_rig("sim") as rig:
        yield rig


@contextmanager
def _hardware_rig(folder: Path) -> Iterator[Rig]:
    with start_emulated_bench(folder) as bench, make_rig("hardware", bench.config) as rig:
        yield rig


RIGS: dict[str, Callable[[Path], AbstractContextManager[Rig]]] = {
    "sim": _sim_rig,
    "hardware": _hardware_rig,
}
"""Rig kind -> a context manager giving a connected rig whose files live in the folder."""

SPEC = TrialSpec(trial_id="contract", volume_ml=50.0, hold_s=0.3, seed=1)

S = 1_000_000_000
SLACK_NS = 1_000_000
"""1 ms: float seconds against integer nanoseconds on the hardware rig's clock."""


@dataclass
class ProtocolTrial:
    """One trial run by the recorder's protocol, with all the rig published."""

    rig: Rig
    samples: list[Sample] = field(default_factory=list)
    metadata: dict[str, Any] = field(default_factory=dict)
    result: ProtocolResult = field(default_factory=ProtocolResult)
    outcome: dict[str, Any] = field(default_factory=dict)
    begin_ns: int = 0
    """Log time just before ``begin_trial`` (the simulator's clock starts its trial there)."""
    end_ns: int = 0
    """Log time just after ``end_trial``."""

    def of(self, topic: str) -> list[Sample]:
        return [s for s in self.samples if s[0] == topic]


def _protocol_rig(name: str) -> object:
    """The emulated bench's whole trial takes seconds (serial emulators, real waits): slow; its
    drivers keep fast tests of their own (tests/rigs/test_drivers_*.py)."""
    return pytest.param(name, marks=pytest.mark.slow if name == "hardware" else ())


@pytest.fixture(scope="module", params=[_protocol_rig(name) for name in sorted(RIGS)])
def protocol_trial(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[ProtocolTrial]:
    with RIGS[request.param](tmp_path_factory.mktemp(request.param)) as rig:
        trial = ProtocolTrial(rig)
        rig.subscribe(lambda *sample: trial.samples.append(sample))
        trial.begin_ns = rig.clock.now_ns()
        trial.metadata = rig.begin_trial(SPEC)
        trial.result = run_trial(rig, SPEC, trial_info=trial.metadata)
        trial.outcome = rig.end_trial()
        trial.end_ns = rig.clock.now_ns()
        yield trial


@pytest.fixture(params=sorted(RIGS))
def rig(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Rig]:
    with RIGS[request.param](tmp_path) as connected:
        yield connected


# -- one trial of the protocol ---------------------------------------------------------------


def test_a_trial_publishes_the_registered_topics_with_their_message_types(
    protocol_trial: ProtocolTrial,
) -> None:
    for topic, _log_ns, _pub_ns, msg in protocol_trial.samples:
        assert topic in topics.TOPICS, topic
        assert msg.DESCRIPTOR.full_name == topics.TOPICS[topic].schema, topic
    published = {s[0] for s in protocol_trial.samples}
    expected = {*topics.REQUIRED_TOPICS, topics.GRIPPER_STATE, topics.GRIPPER_COMMAND}
    if protocol_trial.rig.pump is not None:
        expected.add(topics.PUMP_STATE)
    assert expected <= published
    phases = [
        m.phase for _t, _l, _p, m in protocol_trial.of(topics.EVENTS) if m.kind == TrialEvent.PHASE
    ]
    assert phases == ["approach", "close", "lift", "hold", "release", "done"]
    assert phases == [name for name, _t in protocol_trial.result.phases]


def test_log_time_never_goes_backwards_and_stays_inside_the_trial(
    protocol_trial: ProtocolTrial,
) -> None:
    trial = protocol_trial
    for topic in {s[0] for s in trial.samples}:
        log_times = [log_ns for _t, log_ns, _p, _m in trial.of(topic)]
        assert log_times == sorted(log_times), topic
    for topic, log_ns, pub_ns, _m in trial.samples:
        assert trial.begin_ns - SLACK_NS <= log_ns <= trial.end_ns, topic
        assert pub_ns <= log_ns, topic  # a device stamps a sample before the rig logs it
    starts = [t for _name, t in trial.result.phases]
    assert starts == sorted(starts) and trial.begin_ns <= starts[0] and starts[-1] <= trial.end_ns


def test_the_baseline_frames_come_before_the_close_command(protocol_trial: ProtocolTrial) -> None:
    close_ns = protocol_trial.result.phase_start_ns("close")
    assert close_ns is not None
    approach = [s for s in protocol_trial.of(topics.TACTILE) if s[1] < close_ns]
    assert len(approach) >= 5
    assert all(isinstance(s[3], TactileFrame) for s in approach)


def test_the_outcome_names_drops_events_and_the_final_volume(protocol_trial: ProtocolTrial) -> None:
    outcome = protocol_trial.outcome
    assert isinstance(outcome["drops"], dict) and isinstance(outcome["events"], dict)
    assert "final_measured_volume_ml" in outcome


# -- the rig on its own -----------------------------------------------------------------------


def test_trial_info_says_what_the_log_metadata_needs(rig: Rig) -> None:
    info = rig.begin_trial(TrialSpec(trial_id="info", volume_ml=42.0, seed=3))
    try:
        assert isinstance(info["container"], str) and info["container"]
        assert isinstance(info["rig_name"], str) and info["rig_name"]
        assert info["premeasured_volume_ml"] == 42.0  # the spec's volume wins
        assert isinstance(info["seeds"], dict) and isinstance(info["rig_config"], dict)
    finally:
        rig.end_trial()


def test_wait_and_wait_for_move_log_time_on(rig: Rig) -> None:
    rig.begin_trial(TrialSpec(trial_id="time", volume_ml=10.0, seed=1))
    try:
        readings = [rig.clock.now_ns()]
        rig.wait(0.2)
        readings.append(rig.clock.now_ns())
        assert readings[1] - readings[0] >= 0.2 * S - SLACK_NS
        got = rig.wait_for(topics.TACTILE, timeout_s=1.0)
        readings.append(rig.clock.now_ns())
        assert got is not None and isinstance(got[1], TactileFrame)
        assert readings[1] - SLACK_NS <= got[0] <= readings[2]
        assert rig.latest(topics.TACTILE) is not None
        assert rig.wait_for("/no/such/topic", timeout_s=0.2) is None
        readings.append(rig.clock.now_ns())
        assert readings[3] - readings[2] >= 0.2 * S - SLACK_NS
        assert readings == sorted(readings)
    finally:
        rig.end_trial()


def _gripper_until(rig: Rig, done: Callable[[GripperState], bool], timeout_s: float) -> bool:
    end_ns = rig.clock.now_ns() + int(timeout_s * S)
    while rig.clock.now_ns() < end_ns:
        got = rig.wait_for(topics.GRIPPER_STATE, timeout_s=0.5)
        if got is not None and done(got[1]):
            return True
    return False


def test_the_gripper_closes_on_the_cup_and_opens_again(rig: Rig) -> None:
    rig.begin_trial(TrialSpec(trial_id="grip", volume_ml=30.0, seed=2))
    try:
        rig.wait(0.1)
        opened = rig.latest(topics.GRIPPER_STATE)
        assert opened is not None and not opened[1].object_detected
        force = min(10.0, rig.gripper.max_force_n)
        rig.gripper.command(position_m=0.0, speed_m_s=0.05, force_n=force)
        assert _gripper_until(rig, lambda m: m.object_detected, 3.0), "no object detected"
        latest = rig.latest(topics.GRIPPER_STATE)
        assert latest is not None
        closed_m = latest[1].position_m
        assert closed_m < opened[1].position_m
        rig.gripper.open()
        assert _gripper_until(
            rig, lambda m: not m.object_detected and m.position_m > closed_m + 0.005, 3.0
        ), "the gripper did not open"
    finally:
        rig.end_trial()


def test_pump_set_publishes_the_state_on_each_change(rig: Rig) -> None:
    pump = rig.pump
    assert pump is not None
    states: list[PumpState] = []
    rig.subscribe(lambda topic, _l, _p, m: states.append(m) if topic == topics.PUMP_STATE else None)
    rig.begin_trial(TrialSpec(trial_id="pump", scenario="fill", volume_ml=0.0, seed=4))
    try:
        rig.wait(0.1)
        assert [s.on for s in states] == [False]  # the state at the trial's start
        pump.set(on=True, flow_ml_s=3.0)
        rig.wait(0.2)
        pump.set(on=False)
        rig.wait(0.1)
        assert [(s.on, s.commanded_flow_ml_s) for s in states[1:]] == [(True, 3.0), (False, 3.0)]
        assert pump.flow_ml_s == 3.0
    finally:
        rig.end_trial()


def test_the_pump_states_the_calibration_tolerance_the_safety_limit_allows_for(rig: Rig) -> None:
    """Both rigs by default: 12 % (the hardware config's default; 4 x the simulated pump's 3 %
    calibration spread), so the fill safety limit stands at 168 ml commanded."""
    assert rig.pump is not None
    assert rig.pump.calibration_tolerance_frac == pytest.approx(0.12)
    assert fill_safety_limit_ml(150.0, rig.pump.calibration_tolerance_frac) == pytest.approx(168.0)


def test_a_closed_rig_publishes_nothing_more(rig: Rig) -> None:
    rig.begin_trial(TrialSpec(trial_id="close", volume_ml=10.0, seed=5))
    rig.wait(0.2)
    rig.end_trial()
    after: list[str] = []
    rig.subscribe(lambda topic, *_rest: after.append(topic))
    rig.wait(0.2)
    assert after == []
    rig.disconnect()
    rig.disconnect()  # twice: harmless
    rig.wait(0.1)
    assert after == []
