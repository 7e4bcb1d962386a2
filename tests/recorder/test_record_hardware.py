"""vt-record --rig hardware: a trial from emulated devices (video file camera, tactile skin and
pump on pseudo-terminals, a Robotiq 2F-85 behind a pymodbus RTU server), and a device that
vanishes mid-trial."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from recorder.cli import record_main
from schemas import topics as T
from schemas.log import open_log
from schemas.messages import TrialEvent
from schemas.tactile import MIN_BASELINE_FRAMES
from schemas.validate import check_log
from tests.support.hardware import EmulatedBench, start_emulated_bench


@pytest.fixture
def bench(tmp_path: Path) -> Iterator[EmulatedBench]:
    """A rig without a balance; an object 40 mm across: the fingers stop on it while closing
    (gOBJ = 2)."""
    with start_emulated_bench(
        tmp_path,
        size=(320, 240),
        video_frames=60,
        skin_rate_hz=10.0,
        object_counts=135,
        scale_g=None,
        name="bench rig (emulated)",
        container="pp cup",
        tuning={
            "camera": {"roi_px": "[80, 20, 160, 200]"},
            "tactile": {"scale_ut_per_count": "1.0"},
        },
    ) as emulated:
        yield emulated


def _record(bench: EmulatedBench, out: Path, *extra: str) -> int:
    argv = ["--rig", "hardware", "--config", str(bench.config), "--out", str(out), "-q"]
    return record_main([*argv, "--hold", "0.5", *extra])


def _phases(path: Path) -> list[str]:
    log = open_log(path)
    return [m.message.phase for m in log.messages([T.EVENTS]) if m.message.kind == TrialEvent.PHASE]


@pytest.mark.slow
def test_fill_trial_from_emulated_devices(bench: EmulatedBench, tmp_path: Path) -> None:
    out = tmp_path / "raw"
    assert _record(bench, out, "--fill-to", "2", "--flow", "5") == 0
    path = out / "trial_0000.mcap"
    report = check_log(path)
    assert report.ok, report.lines()
    log = open_log(path)
    assert log.metadata.rig == "hardware" and log.metadata.scenario == "fill"
    assert log.metadata.rig_name == "bench rig (emulated)"
    assert log.metadata.camera_roi_px == [80, 20, 160, 200]  # the config's [camera] roi_px
    assert _phases(path) == ["approach", "close", "lift", "fill", "hold", "release", "done"]
    # The skin's pre-contact baseline: the protocol waited for its frames before closing.
    starts = {
        m.message.phase: m.log_time_ns
        for m in log.messages([T.EVENTS])
        if m.message.kind == TrialEvent.PHASE
    }
    approach = [
        m
        for m in log.messages([T.TACTILE])
        if starts["approach"] <= m.log_time_ns < starts["close"]
    ]
    assert len(approach) >= MIN_BASELINE_FRAMES
    pumps = [m.message for m in log.messages([T.PUMP_STATE])]
    assert any(p.on and p.source == "protocol" for p in pumps) and not pumps[-1].on
    assert bench.pump.requests.count("ON") == 1 and bench.pump.requests[-1] == "OFF"
    commands = [m.message for m in log.messages([T.GRIPPER_COMMAND])]
    assert {c.source for c in commands} == {"protocol"}
    # Real timestamps: log times are wall-clock based and follow the monotonic clock.
    times = [m.log_time_ns for m in log.messages([T.CAMERA])]
    assert times == sorted(times) and abs(log.metadata.start_time_ns - times[0]) < 5e9


@pytest.mark.slow
def test_tactile_skin_unplugged_mid_trial_ends_it_incomplete(
    bench: EmulatedBench, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "raw"
    timer = threading.Timer(1.5, bench.skin.unplug)
    timer.start()
    try:
        rc = _record(bench, out)
    finally:
        timer.cancel()
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and "tactile" in err.lower() and "Traceback" not in err
    path = out / "trial_0000.mcap"
    log = open_log(path)  # closed: readable without allow_truncated
    assert log.status == "incomplete"
    assert log.outcome is not None and "tactile" in log.outcome.reason.lower()
    faults = [m.message for m in log.messages([T.EVENTS]) if m.message.kind == TrialEvent.FAULT]
    assert len(faults) == 1
    assert log.counts()[T.CAMERA] > 10
