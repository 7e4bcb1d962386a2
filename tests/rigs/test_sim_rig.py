"""SimRig behind the Rig interface: streams, clock, determinism, commands and bad input."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from recorder.protocol import run_trial
from rigs.rig import Rig, TrialSpec
from rigs.sim import SIM_EPOCH_NS, SimConfig, SimRig, sub_seeds
from schemas import topics
from schemas import vt_liquid_pb2 as pb
from schemas.errors import ConfigError, DeviceError
from schemas.tactile import N_CHANNELS
from tests.support.sim import Recording, drive_trial, new_rig


def _payloads(rec_messages: list) -> list[tuple[str, int, int, bytes]]:
    return [(name, t, p, m.SerializeToString(deterministic=True)) for name, t, p, m in rec_messages]


def test_is_a_rig_with_the_protocol_devices() -> None:
    rig = SimRig()
    assert isinstance(rig, Rig) and rig.kind == "sim"
    assert (rig.camera.width, rig.camera.height, rig.camera.fps) == (640, 480, 30.0)
    assert rig.tactile.rate_hz == 10.0 and rig.tactile.bad_frames == 0
    assert rig.gripper.max_force_n == 20.0
    assert rig.pump.flow_ml_s == 5.0
    assert rig.ground_truth_ml() is None


@pytest.mark.slow
def test_same_seed_gives_identical_bytes_and_other_seeds_differ() -> None:
    a = drive_trial(new_rig(), volume_ml=None, seed=42, hold_s=0.5)
    b = drive_trial(new_rig(), volume_ml=None, seed=42, hold_s=0.5)
    c = drive_trial(new_rig(), volume_ml=None, seed=43, hold_s=0.5)
    assert _payloads(a.messages) == _payloads(b.messages)
    assert a.metadata == b.metadata
    assert a.metadata["seeds"] == {"trial": 42, **sub_seeds(42)}
    # another seed: another volume, other nuisances, other pixels, other tactile values
    assert c.metadata["premeasured_volume_ml"] != a.metadata["premeasured_volume_ml"]
    images_a = [m.data for _t, m in a.of(topics.CAMERA)]
    images_c = [m.data for _t, m in c.of(topics.CAMERA)]
    assert len(images_a) == len(images_c) and all(
        x != y for x, y in zip(images_a, images_c, strict=True)
    )
    tact_a = [list(m.flux_ut) for _t, m in a.of(topics.TACTILE)]
    tact_c = [list(m.flux_ut) for _t, m in c.of(topics.TACTILE)]
    assert all(x != y for x, y in zip(tact_a, tact_c, strict=True))


def test_streams_rates_order_and_clock(short_sim_trial: Recording) -> None:
    rec = short_sim_trial  # static, 50 ml, seed 1
    start = SIM_EPOCH_NS
    assert rec.metadata["start_time_ns"] == start
    times = [t for _n, t, _p, _m in rec.messages]
    assert times == sorted(times) and times[0] == start
    assert all(p == t for _n, t, p, _m in rec.messages)
    duration_s = (times[-1] - start) * 1e-9
    cam = rec.of(topics.CAMERA)
    tac = rec.of(topics.TACTILE)
    gt = rec.of(topics.GROUND_TRUTH)
    grip = rec.of(topics.GRIPPER_STATE)
    assert len(cam) == round(duration_s * 30) + 1
    assert len(tac) == len(gt) == len(grip) == round(duration_s * 10) + 1
    assert [t for t, _m in tac] == [start + i * 100_000_000 for i in range(len(tac))]
    assert [t for t, _m in gt] == [t for t, _m in tac]
    assert [t for t, _m in cam][:4] == [
        start,
        start + 33_333_333,
        start + 66_666_666,
        start + 100_000_000,
    ]
    for i, (t, m) in enumerate(tac):
        assert m.capture_time_ns == t and m.sequence == i and m.sensor_id == "sim-skin-20260101"
        assert len(m.flux_ut) == N_CHANNELS and np.all(np.isfinite(m.flux_ut))
    for t, m in gt:
        assert (
            m.source == pb.VolumeSample.SIMULATOR and m.sample_time_ns == t and m.volume_ml == 50.0
        )
    t0, img = cam[10]
    assert img.format == "jpeg" and img.frame_id == "camera"
    assert img.timestamp.seconds * 1_000_000_000 + img.timestamp.nanos == t0
    frame = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR)
    assert frame is not None and frame.shape == (480, 640, 3)
    detected = [m.object_detected for _t, m in grip]
    assert not detected[0] and any(detected)
    assert grip[0][1].position_m == pytest.approx(0.085)


def test_batch_index_moves_the_clock_by_hours() -> None:
    rig = new_rig()
    md = rig.begin_trial(TrialSpec(trial_id="b", volume_ml=10.0, seed=1, batch_index=3))
    assert md["start_time_ns"] == SIM_EPOCH_NS + 3 * 3600 * 1_000_000_000
    assert rig.clock.now_ns() == md["start_time_ns"]
    rig.wait(0.25)
    assert rig.clock.now_ns() == md["start_time_ns"] + 250_000_000


def test_a_wait_under_half_a_physics_step_still_moves_the_clock_so_an_open_loop_fill_ends() -> None:
    # A wait once rounded to whole physics steps, so a remainder under half a step let no time
    # pass: the open-loop fill, waiting out its last remainder, never ended.
    rig = new_rig()
    rig.begin_trial(TrialSpec(trial_id="h", volume_ml=10.0, seed=1))
    step_ns = 1_000_000_000 // rig.config.physics_rate_hz
    before = rig.clock.now_ns()
    rig.wait(0.1 / rig.config.physics_rate_hz)
    assert rig.clock.now_ns() - before == step_ns
    rig.wait(0.0)
    assert rig.clock.now_ns() - before == step_ns  # no time asked, none passes
    rig.end_trial()
    # 5 ml at 3 ml/s: 1.666... s of pumping, not a whole number of steps
    spec = TrialSpec(
        trial_id="f", scenario="fill", volume_ml=10.0, target_ml=15.0, flow_ml_s=3.0, hold_s=0.0
    )
    info = rig.begin_trial(spec)
    result = run_trial(rig, spec, trial_info=info)
    rig.end_trial()
    assert result.fill_stop == "open_loop"
    # exact to the clock's resolution: at most one physics step of flow over
    assert 5.0 <= result.pumped_ml <= 5.0 + 3.0 * step_ns * 1e-9 + 1e-9


def test_wait_for_returns_the_next_sample_or_none_after_the_timeout() -> None:
    rig = new_rig()
    rig.begin_trial(TrialSpec(trial_id="w", volume_ml=10.0, seed=1))
    got = rig.wait_for(topics.TACTILE)
    assert got is not None
    t, msg = got
    assert t == SIM_EPOCH_NS and msg.sequence == 0
    got = rig.wait_for(topics.TACTILE)
    assert got is not None
    t, msg = got
    assert t == SIM_EPOCH_NS + 100_000_000 and msg.sequence == 1
    assert rig.latest(topics.TACTILE) == (t, msg)
    before = rig.clock.now_ns()
    assert rig.wait_for("/no/such/topic", timeout_s=0.3) is None
    assert rig.clock.now_ns() - before == 300_000_000


def test_pump_state_is_published_on_change_with_its_source() -> None:
    rig = new_rig()
    seen: list[tuple[int, pb.PumpState]] = []
    rig.subscribe(
        lambda topic, t, p, m: seen.append((t, m)) if topic == topics.PUMP_STATE else None
    )
    rig.begin_trial(TrialSpec(trial_id="p", scenario="fill", volume_ml=0.0, seed=1))
    rig.wait(0.2)
    assert [m.on for _t, m in seen] == [False]  # the initial state
    now = rig.clock.now_ns()
    rig.pump.set(on=True, flow_ml_s=6.0, source="pump_controller")
    rig.pump.set(on=True, flow_ml_s=6.0, source="pump_controller")  # no change, no message
    rig.wait(0.1)
    rig.pump.set(on=True, flow_ml_s=40.0)  # clamped to the pump's range
    rig.pump.set(on=False)
    assert [(m.on, m.commanded_flow_ml_s, m.source) for _t, m in seen[1:]] == [
        (True, 6.0, "pump_controller"),
        (True, 15.0, "protocol"),
        (False, 15.0, "protocol"),
    ]
    assert seen[1][0] == now and seen[1][1].capture_time_ns == now


def test_commands_take_effect_at_the_current_simulated_time() -> None:
    rig = new_rig()
    rig.begin_trial(TrialSpec(trial_id="c", scenario="fill", volume_ml=0.0, seed=2))
    rig.wait(0.5)
    rig.pump.set(on=True, flow_ml_s=10.0)
    cfg = rig.config.pump
    rig.wait(cfg.on_latency_s - 0.02)
    world = rig.world
    assert world is not None and world.nozzle_flow_ml_s == 0.0  # still inside the on latency
    rig.wait(0.3)
    assert world.nozzle_flow_ml_s > 5.0


def test_volume_is_drawn_from_the_seed_when_not_given() -> None:
    rig = new_rig()
    volumes = [
        rig.begin_trial(TrialSpec(trial_id="v", seed=s))["premeasured_volume_ml"]
        for s in (5, 6, 7, 5)
    ]
    assert volumes[0] == volumes[3]  # reproducible from the seed
    assert len(set(volumes)) == 3 and all(0.0 <= v <= 150.0 for v in volumes)
    assert rig.ground_truth_ml() == volumes[3]
    md = new_rig().begin_trial(TrialSpec(trial_id="f", scenario="fill", seed=5))
    assert md["premeasured_volume_ml"] == 0.0


def test_metadata_describes_the_trial() -> None:
    md = new_rig(SimConfig.from_dict({"name": "lab-copy"})).begin_trial(
        TrialSpec(trial_id="m", volume_ml=30.0, seed=9)
    )
    for key in (
        "container",
        "premeasured_volume_ml",
        "seeds",
        "rig_config",
        "rig_name",
        "grip_force_n",
        "grip_force_perturbation_n",
        "contact_offset_along_gravity_mm",
        "contact_offset_along_finger_mm",
    ):
        assert key in md
    assert (
        md["container"] == "pp-cup-50-70x90" and md["rig_name"] == "vt-liquid simulator (lab-copy)"
    )
    assert SimConfig.from_dict(md["rig_config"]) == SimConfig.from_dict({"name": "lab-copy"})
    assert abs(md["contact_offset_along_finger_mm"]) <= 4.0


def test_end_trial_reports_the_outcome() -> None:
    rec = drive_trial(new_rig(), volume_ml=70.0, seed=3, hold_s=0.5)
    assert rec.outcome["final_measured_volume_ml"] == 70.0
    assert rec.outcome["drops"] == {}
    assert rec.outcome["events"] == {"slip": 0, "deformation": 0}


def test_bad_input_raises_typed_errors() -> None:
    rig = new_rig()
    with pytest.raises(DeviceError, match="no trial running"):
        rig.gripper.command(position_m=0.0, speed_m_s=0.05, force_n=4.0)
    with pytest.raises(DeviceError, match="no trial running"):
        rig.end_trial()
    with pytest.raises(ConfigError, match="volume_ml must be within 0-247"):
        rig.begin_trial(TrialSpec(trial_id="x", volume_ml=400.0, seed=1))
    with pytest.raises(ConfigError, match="scenario"):
        rig.begin_trial(TrialSpec(trial_id="x", scenario="pour", seed=1))
    with pytest.raises(ConfigError, match="grip_force_n"):
        rig.begin_trial(TrialSpec(trial_id="x", grip_force_n=50.0, seed=1))
    rig.begin_trial(TrialSpec(trial_id="x", volume_ml=10.0, seed=1))
    with pytest.raises(ConfigError, match="gripper force_n must be finite"):
        rig.gripper.command(position_m=0.0, speed_m_s=0.05, force_n=float("nan"))
    with pytest.raises(ConfigError, match="pump flow_ml_s"):
        rig.pump.set(on=True, flow_ml_s=-1.0)
    with pytest.raises(ConfigError, match="wait seconds"):
        rig.wait(-1.0)
    with pytest.raises(ConfigError, match="arm lift height_m"):
        rig.arm.lift(float("inf"))


def test_any_order_of_commands_is_handled() -> None:
    rig = new_rig()
    rig.begin_trial(TrialSpec(trial_id="o", volume_ml=60.0, seed=4))
    rig.arm.lift(0.05)  # lift with open jaws: the cup stays on the table
    rig.wait(0.8)
    world = rig.world
    assert world is not None and world.cup_z_m == 0.0
    rig.gripper.command(position_m=0.0, speed_m_s=0.05, force_n=4.0)  # jaws close above the cup
    rig.wait(1.0)
    assert world.force_n == 0.0
    rig.arm.lower()  # closed jaws come down onto the rim: they cannot pass it
    rig.wait(1.0)
    assert world.force_n == 0.0 and world.cup_z_m == 0.0
    rig.gripper.open()
    rig.wait(0.5)
    rig.gripper.command(position_m=0.0, speed_m_s=0.05, force_n=4.0)
    rig.wait(1.0)
    assert world.force_n == pytest.approx(4.0, abs=0.8)
    rig.pump.set(on=True)
    rig.arm.move(dx_m=0.1)  # carry the cup away from the nozzle: the stream misses
    rig.wait(2.0)
    rig.end_trial()
    assert world.spilled_ml > 0.0


def test_realtime_paces_waits_to_the_wall_clock() -> None:
    rig = SimRig(realtime=True)
    rig.begin_trial(TrialSpec(trial_id="r", volume_ml=10.0, seed=1))
    start = time.monotonic()
    rig.wait(0.3)
    assert time.monotonic() - start >= 0.28


def test_a_camera_free_rig_has_the_same_physics_value_for_value() -> None:
    def fill(rig: SimRig) -> Recording:
        return drive_trial(
            rig, volume_ml=5.0, seed=21, fill_flow_ml_s=8.0, fill_to_ml=35.0, hold_s=1.0
        )

    with_camera = fill(new_rig())
    free_rig = new_rig(SimConfig.from_dict({"camera": {"enabled": False}}))
    assert not free_rig.camera_enabled and not free_rig.camera.enabled
    without = fill(free_rig)
    assert len(with_camera.of(topics.CAMERA)) > 200 and not without.of(topics.CAMERA)
    for topic in (
        topics.TACTILE,
        topics.GROUND_TRUTH,
        topics.GRIPPER_STATE,
        topics.PUMP_STATE,
        topics.EVENTS,
    ):
        a = [(t, m.SerializeToString(deterministic=True)) for t, m in with_camera.of(topic)]
        b = [(t, m.SerializeToString(deterministic=True)) for t, m in without.of(topic)]
        assert a == b, topic
    volumes = [m.volume_ml for _t, m in without.of(topics.GROUND_TRUTH)]
    assert volumes[-1] > 35.0 and len(set(volumes)) > 20, "a real fill, not a constant"
    assert with_camera.outcome == without.outcome
    # The metadata says which rig drew frames; everything else it records is the same.
    assert with_camera.metadata["rig_config"]["camera"]["enabled"] is True
    assert without.metadata["rig_config"]["camera"]["enabled"] is False
    assert without.metadata["camera_enabled"] is False
    assert "camera_jpeg_quality" not in without.metadata


def test_camera_free_rig_from_the_constructor() -> None:
    rig = SimRig(camera=False)
    assert not rig.camera_enabled and rig.config.camera.enabled is False
    assert SimRig(SimConfig.from_dict({"camera": {"enabled": False}}), camera=True).camera_enabled
    rig.connect()
    rig.begin_trial(TrialSpec(trial_id="n", volume_ml=10.0, seed=1))
    assert rig.renderer is None
    seen: list[str] = []
    rig.subscribe(lambda topic, t, p, m: seen.append(topic))
    rig.wait(0.5)
    assert topics.TACTILE in seen and topics.CAMERA not in seen
