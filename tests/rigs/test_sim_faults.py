"""Sensor faults injected into the simulated rig (``[sim.faults]``): each one happens at its
stated time in a recorded fill, the table is in the log's rig config, and with no fault the rig
is the rig without faults, byte for byte.

The fills are open loop (``vt-record --fill-to``): the pump runs for its commanded volume
whatever the skin says, so a trial with a fault and the same seed without it differ only where
the fault acts.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from google.protobuf.message import Message

from recorder.session import record_trial
from rigs.factory import make_rig
from rigs.rig import Rig, TrialSpec
from rigs.sim import SimConfig, SimRig
from rigs.sim.faults import GLITCH_S, full_scale_ut
from schemas import topics
from schemas.errors import ConfigError
from schemas.log import TrialLog, open_log

SEED = 7
FILL: dict[str, Any] = {
    "scenario": "fill",
    "volume_ml": 0.0,
    "target_ml": 30.0,
    "flow_ml_s": 10.0,
    "hold_s": 0.5,
}
"""Three seconds of pumping, open loop."""
PERIOD_NS = 100_000_000
"""The skin's frame period (10 Hz)."""
NO_CAMERA = {"camera": {"enabled": False}}


def _record(rig: Rig, path: Path, **spec: Any) -> TrialLog:
    rig.connect()
    try:
        kw = {**FILL, **spec}
        result = record_trial(rig, TrialSpec(trial_id=path.stem, seed=SEED, **kw), path)
    finally:
        rig.disconnect()
    assert result.status == "complete"
    return open_log(path)


def _sim(faults: dict[str, Any] | None, *, camera: bool = False) -> SimRig:
    data: dict[str, Any] = {} if camera else dict(NO_CAMERA)
    if faults is not None:
        data["faults"] = faults
    return SimRig(SimConfig.from_dict(data))


def _pump_on_ns(log: TrialLog) -> int:
    return next(m.log_time_ns for m in log.messages([topics.PUMP_STATE]) if m.message.on)


def _tactile(log: TrialLog) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(log times ns, (n, 27) float32 frames, sequence numbers)."""
    rows = list(log.messages([topics.TACTILE]))
    times = np.array([m.log_time_ns for m in rows], dtype=np.int64)
    frames = np.array([list(m.message.flux_ut) for m in rows], dtype=np.float32)
    return times, frames, np.array([m.message.sequence for m in rows])


def _phases(log: TrialLog) -> list[tuple[str, int]]:
    return [
        (m.message.phase, m.log_time_ns) for m in log.messages([topics.EVENTS]) if m.message.phase
    ]


def _payloads(log: TrialLog, topic: str) -> list[tuple[int, bytes]]:
    return [(r.log_time_ns, r.data) for r in log.raw if r.topic == topic]


@pytest.fixture(scope="module")
def baseline(tmp_path_factory: pytest.TempPathFactory) -> TrialLog:
    """The fill without faults (camera-free), seed 7."""
    return _record(_sim(None), tmp_path_factory.mktemp("faults") / "baseline.mcap")


# -- no faults: nothing changes -----------------------------------------------------------------


def test_an_absent_empty_or_all_off_faults_table_changes_nothing(
    baseline: TrialLog, tmp_path: Path
) -> None:
    off = "\n".join(
        f'{key} = "off"'
        for key in (
            "skin_freeze_after_s",
            "skin_silent_after_s",
            "skin_silent_s",
            "skin_glitch_after_s",
            "camera_freeze_after_s",
        )
    )
    logs = {}
    for name, table in (
        ("absent", ""),
        ("empty", "[sim.faults]\n"),
        ("off", f"[sim.faults]\n{off}\n"),
    ):
        config = tmp_path / f"{name}.toml"
        config.write_text(f'[rig]\nkind = "sim"\n\n[sim.camera]\nenabled = false\n\n{table}')
        logs[name] = _record(make_rig("sim", config), tmp_path / f"{name}.mcap")
    logs["python"] = _record(_sim({}), tmp_path / "python.mcap")
    want = _payloads(baseline, topics.TACTILE)
    assert len(want) > 60
    for name, log in logs.items():
        assert _payloads(log, topics.TACTILE) == want, name
        assert [(r.topic, r.log_time_ns, r.data) for r in log.raw] == [
            (r.topic, r.log_time_ns, r.data) for r in baseline.raw
        ], name
    assert baseline.metadata.rig_config["faults"] == dict.fromkeys(SimConfig().to_dict()["faults"])


# -- each fault at its time ---------------------------------------------------------------------


def test_the_faults_table_is_recorded_in_the_logs_rig_config(tmp_path: Path) -> None:
    log = _record(_sim({"skin_silent_after_s": 0.5, "skin_silent_s": 0.3}), tmp_path / "s.mcap")
    assert log.metadata.rig_config["faults"] == {
        "skin_freeze_after_s": None,
        "skin_silent_after_s": 0.5,
        "skin_silent_s": 0.3,
        "skin_glitch_after_s": None,
        "camera_freeze_after_s": None,
    }
    assert "faults" in log.metadata.seeds


def test_a_frozen_skin_repeats_its_last_frame_from_the_stated_time(
    baseline: TrialLog, tmp_path: Path
) -> None:
    log = _record(_sim({"skin_freeze_after_s": 1.0}), tmp_path / "freeze.mcap")
    start_ns = _pump_on_ns(log) + 1_000_000_000
    fill_ns = next(t for p, t in _phases(log) if p == "fill")
    assert _pump_on_ns(log) == fill_ns == _pump_on_ns(baseline)
    times, frames, seq = _tactile(log)
    base_times, base_frames, base_seq = _tactile(baseline)
    np.testing.assert_array_equal(times, base_times)
    np.testing.assert_array_equal(seq, base_seq)  # fresh log times and sequence numbers
    before, after = times < start_ns, times >= start_ns
    assert after.sum() > 30
    np.testing.assert_array_equal(frames[before], base_frames[before])
    last = frames[before][-1]
    assert all(np.array_equal(f, last) for f in frames[after])  # the same 27 values
    assert len({f.tobytes() for f in base_frames[after]}) == after.sum()  # a live skin varies


def test_a_silent_skin_publishes_no_frame_for_the_stated_time_then_resumes(
    baseline: TrialLog, tmp_path: Path
) -> None:
    faults = {"skin_silent_after_s": 1.0, "skin_silent_s": 0.75}
    log = _record(_sim(faults), tmp_path / "silent.mcap")
    start_ns = _pump_on_ns(log) + 1_000_000_000
    end_ns = start_ns + 750_000_000
    times, frames, seq = _tactile(log)
    base_times, base_frames, base_seq = _tactile(baseline)
    kept = (base_times < start_ns) | (base_times >= end_ns)
    missing = int((~kept).sum())
    assert missing in (7, 8)  # 0.75 s at 10 Hz
    np.testing.assert_array_equal(times, base_times[kept])
    # the frames around the silence are the ones the skin would have sent; the sequence
    # numbers jump over the frames it measured but did not send
    np.testing.assert_array_equal(frames, base_frames[kept])
    np.testing.assert_array_equal(seq, base_seq[kept])
    gaps = np.diff(times)
    assert gaps.max() == (missing + 1) * PERIOD_NS and (gaps == PERIOD_NS).sum() == len(gaps) - 1
    gap_at = int(np.argmax(gaps))
    assert times[gap_at] < start_ns <= times[gap_at] + PERIOD_NS
    assert times[gap_at + 1] >= end_ns > times[gap_at + 1] - PERIOD_NS
    # only the skin falls silent: ground truth and the gripper's state go on
    for topic in (topics.GROUND_TRUTH, topics.GRIPPER_STATE):
        assert _payloads(log, topic) == _payloads(baseline, topic)


def test_a_glitching_skin_sends_a_second_of_full_scale_outliers(
    baseline: TrialLog, tmp_path: Path
) -> None:
    log = _record(_sim({"skin_glitch_after_s": 1.5}), tmp_path / "glitch.mcap")
    start_ns = _pump_on_ns(log) + 1_500_000_000
    times, frames, _seq = _tactile(log)
    base_times, base_frames, _ = _tactile(baseline)
    np.testing.assert_array_equal(times, base_times)
    glitch = (times >= start_ns) & (times < start_ns + round(GLITCH_S * 1e9))
    assert glitch.sum() == 10
    np.testing.assert_array_equal(frames[~glitch], base_frames[~glitch])
    scale = full_scale_ut()
    assert np.abs(base_frames).max() < 0.3 * np.abs(scale).min()  # far from the rails
    for frame, live in zip(frames[glitch], base_frames[glitch], strict=True):
        changed = frame != live
        at_rail = (frame == scale[0]) | (frame == scale[1])
        assert np.array_equal(changed, at_rail)  # a channel is either true or at full scale
        taxels = changed.reshape(9, 3)
        assert taxels.all(axis=1).sum() >= 2 and (taxels.any(axis=1) == taxels.all(axis=1)).all()
    # seeded: the same trial glitches the same way
    again = _record(_sim({"skin_glitch_after_s": 1.5}), tmp_path / "again.mcap")
    assert _payloads(again, topics.TACTILE) == _payloads(log, topics.TACTILE)


def test_a_frozen_camera_repeats_its_last_jpeg_from_the_stated_time(tmp_path: Path) -> None:
    log = _record(
        _sim({"camera_freeze_after_s": 0.5}, camera=True),
        tmp_path / "camera.mcap",
        target_ml=10.0,
        hold_s=0.0,
    )
    start_ns = _pump_on_ns(log) + 500_000_000
    frames = [(m.log_time_ns, m.message.data) for m in log.messages([topics.CAMERA])]
    before = [jpeg for t, jpeg in frames if t < start_ns]
    after = [jpeg for t, jpeg in frames if t >= start_ns]
    assert len(before) > 60 and len(after) > 40
    assert len(set(before)) == len(before)  # a live camera: every frame differs
    assert after == [before[-1]] * len(after)  # then the same JPEG bytes


# -- the table's errors ---------------------------------------------------------------------------


def test_a_rig_configs_faults_table_is_checked_with_one_line_errors(tmp_path: Path) -> None:
    config = tmp_path / "rig.toml"
    cases = {
        "skin_freeze_s = 2.0": r"\[sim\.faults\] unknown key 'skin_freeze_s'; did you mean "
        r"'skin_freeze_after_s'\? \(known keys: camera_freeze_after_s, skin_freeze_after_s, ",
        "skin_silent_after_s = 2.0": r"\[sim\.faults\] skin_silent_s is needed with "
        r"skin_silent_after_s: write skin_silent_s = SECONDS",
        "skin_silent_s = 2.0": r"\[sim\.faults\] skin_silent_after_s is needed with skin_silent_s",
        "skin_glitch_after_s = -1": r"\[sim\.faults\] skin_glitch_after_s must be at least 0",
        'camera_freeze_after_s = "never"': r"\[sim\.faults\] camera_freeze_after_s must be \"off\" or a number",
    }
    for line, match in cases.items():
        config.write_text(f'[rig]\nkind = "sim"\n\n[sim.faults]\n{line}\n')
        with pytest.raises(ConfigError, match=rf"^{config}: {match}") as info:
            make_rig("sim", config)
        assert "\n" not in str(info.value)


def test_a_trial_whose_pump_never_runs_has_no_faults() -> None:
    faults = {"skin_freeze_after_s": 0.0, "skin_silent_after_s": 0.0, "skin_silent_s": 9.0}
    published: list[list[tuple[str, int, bytes]]] = []
    for rig in (_sim(faults), _sim(None)):
        got: list[tuple[str, int, bytes]] = []

        def sink(topic: str, t: int, _p: int, msg: Message, got: list = got) -> None:
            got.append((topic, t, msg.SerializeToString()))

        rig.subscribe(sink)
        rig.connect()
        rig.begin_trial(TrialSpec(trial_id="static", volume_ml=40.0, seed=SEED))
        rig.wait(2.0)
        rig.end_trial()
        published.append(got)
    assert published[0] == published[1] and len(published[0]) > 40
