"""The pre-contact baseline the estimator captures itself (replay and closed loop), the grip
force a step carries, and the estimator passing both to the shared preprocessing."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from labeling.cli import main as label_main
from recorder.writer import TrialWriter
from replay import estimator as estimator_module
from replay.baseline import BaselineTracker, log_baseline
from replay.cli import fill_main, replay_main
from replay.controllers import GraspPlans
from replay.estimator import Estimator
from replay.pipeline import HELD_PHASES, Pipeline
from replay.player import Step, play
from schemas import topics as T
from schemas.errors import CheckpointError
from schemas.log import open_log
from schemas.metadata import TrialOutcome
from schemas.tactile import BASELINE_PHASE, MIN_BASELINE_FRAMES, pre_contact_baseline
from tests.support.replay import (
    FILLED,
    sim_grip_checkpoint,
    sim_tactile_checkpoint,
    tared_checkpoint,
)
from tests.support.training import one_thread  # noqa: F401  (one torch thread in this module)
from training.inference import predict


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("baseline")


@pytest.fixture(scope="module")
def tared(work: Path) -> Path:
    raw = sim_tactile_checkpoint(work)
    return tared_checkpoint(raw, raw.parent / "dataset", work / "tared.ckpt")


def _step(phase: str, value: float, index: int = 0) -> Step:
    return Step(index, index, np.full(27, value, np.float32), None, None, False, 0.0, phase)


def test_the_tracker_takes_the_approach_frames_until_the_fingers_close() -> None:
    tracker = BaselineTracker()
    tracker.observe(_step("", 99.0))  # before the first phase event: not the baseline phase
    assert tracker.baseline_ut() is None
    for i, v in enumerate((1.0, 5.0, 2.0, math.nan, 4.0)):
        tracker.observe(_step(BASELINE_PHASE, v, i))
    assert tracker.frames == 4 and not tracker.final  # the NaN frame is dropped
    np.testing.assert_array_equal(tracker.baseline_ut(), np.full(27, 3.0, np.float32))
    tracker.observe(_step("close", 50.0))
    tracker.observe(_step(BASELINE_PHASE, 60.0))  # a later approach is not pre-contact
    assert tracker.final and tracker.frames == 4 and tracker.short == (MIN_BASELINE_FRAMES > 4)
    np.testing.assert_array_equal(tracker.baseline_ut(), np.full(27, 3.0, np.float32))


def test_the_baseline_of_a_log_is_the_labelers_and_is_causal(fill_log: Path, work: Path) -> None:
    log = open_log(fill_log)
    tracker = BaselineTracker()
    frames, times, seen = [], [], []
    close_ns = None
    for _, step in play(log):
        if step is None:
            continue
        tracker.observe(step)
        if step.phase == BASELINE_PHASE:
            frames.append(step.tactile_ut)
            times.append(step.time_ns)
            # at every approach step the baseline is that of the frames so far: nothing later
            seen.append(np.array_equal(tracker.baseline_ut(), pre_contact_baseline(frames)))
        elif close_ns is None and step.phase:
            close_ns = step.phase_since_ns
    assert all(seen) and close_ns is not None
    # final: the frames logged before the close event (one at its very time is not pre-contact)
    before = [f for f, t in zip(frames, times, strict=True) if t < close_ns]
    assert log_baseline(log).frames == tracker.frames == len(before) >= MIN_BASELINE_FRAMES
    np.testing.assert_array_equal(tracker.baseline_ut(), pre_contact_baseline(before))

    dataset = work / "dataset"
    assert label_main([str(fill_log.parent), "--out", str(dataset), "-q"]) == 0
    (table,) = [pq.read_table(p) for p in sorted((dataset / "trials").glob("*.parquet"))]
    labeled = np.asarray(table.column("tactile_baseline_ut").to_pylist(), np.float32)
    np.testing.assert_array_equal(labeled, np.broadcast_to(tracker.baseline_ut(), labeled.shape))


def test_a_tared_model_estimates_with_the_captured_baseline_through_trainings_path(
    fill_log: Path, tared: Path
) -> None:
    est = Estimator.load(tared, threads=1)
    assert est.needs_baseline and est.info.tactile_input == "tared"
    log = open_log(fill_log)
    baseline = log_baseline(log).baseline_ut()
    pipe = Pipeline(est, target_ml=None, plans=GraspPlans.around(4.0))
    held = differs = 0
    for _, step in play(log):
        if step is None:
            continue
        d = pipe.step(step)
        if step.phase not in HELD_PHASES:
            assert math.isnan(d.estimate.volume_ml) and d.estimate.latency_ns == 0
            continue
        held += 1
        # the frame the estimator saw: the step's, read glitches replaced (Pipeline._despike)
        frame = d.step.tactile_ut
        expected, _ = predict(est.model, est.info, None, frame, baseline_ut=baseline)
        assert d.estimate.volume_ml == expected
        # the baseline matters: without it the raw values would give another volume
        shifted, _ = predict(est.model, est.info, None, frame, baseline_ut=baseline + 5)
        differs += shifted != expected
    assert held > 10 and differs > held // 2


def _without_approach_frames(src: Path, dst: Path) -> Path:
    """A copy of a log whose tactile frames of the approach are left out."""
    log = open_log(src)
    close = next(
        m.log_time_ns
        for m in log.messages([T.EVENTS])
        if m.message.kind == m.message.PHASE and m.message.phase == "close"
    )
    writer = TrialWriter(dst, log.metadata, topics=list(log.channels), fsync=False)
    for raw in log.raw:
        if raw.topic == T.TACTILE and raw.log_time_ns < close:
            continue
        writer.write(raw.topic, log.decode(raw), log_time_ns=raw.log_time_ns)
    writer.close(TrialOutcome(status="complete"))
    return dst


def test_a_tared_model_refuses_a_log_without_a_baseline_in_one_line(
    fill_log: Path, tared: Path, work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bare = _without_approach_frames(fill_log, work / "no_approach.mcap")
    out = work / "no_approach.json"
    argv = [str(bare), "--model", str(tared), "--json", str(out), "--threads", "1"]
    assert replay_main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no pre-contact baseline" in err and "tared" in err, err
    assert not out.exists()


def test_a_closed_loop_fill_captures_the_baseline_live_as_a_replay_does(
    tared: Path, work: Path
) -> None:
    out, summary = work / "tared_fills", work / "tared_fills.json"
    argv = [
        "--model", str(tared), "--target", "40", "--flow-ml-s", "10", "--hold-s", "0.3",
        "--out", str(out), "--threads", "1", "--seed", "5", "--json", str(summary),
    ]  # fmt: skip
    assert fill_main(argv) in FILLED
    (run,) = json.loads(summary.read_text())["runs_detail"]
    live_log = out / "fill_0000.mcap"
    log = open_log(live_log)
    assert run["baseline_frames"] == log_baseline(log).frames >= MIN_BASELINE_FRAMES
    replayed = work / "tared_replayed.mcap"
    argv = [str(live_log), "--model", str(tared), "--out", str(replayed), "--threads", "1"]
    assert replay_main(argv) == 0
    live = {m.message.input_time_ns: m.message.volume_ml for m in log.messages([T.ESTIMATE])}
    again = {
        m.message.input_time_ns: m.message.volume_ml
        for m in open_log(replayed).messages([T.ESTIMATE])
    }
    # the replay estimates batches of steps: the same inputs to float32 rounding (a baseline
    # off by one frame moves an estimate by far more)
    assert live and {t: again[t] for t in live} == pytest.approx(live, rel=1e-5, abs=1e-4)


def test_a_step_carries_the_newest_measured_grip_force(fill_log: Path) -> None:
    log = open_log(fill_log)
    newest = math.nan
    checked = 0
    for item, step in play(log):
        if item.topic == T.GRIPPER_STATE:
            newest = item.message.force_n
        if step is not None:
            assert step.grip_force_n == newest or (
                math.isnan(newest) and math.isnan(step.grip_force_n)
            )
            checked += math.isfinite(step.grip_force_n)
    assert checked > 10


def _without(src: Path, dst: Path, topic: str) -> Path:
    log = open_log(src)
    writer = TrialWriter(dst, log.metadata, topics=[t for t in log.channels if t != topic])
    for raw in log.raw:
        if raw.topic != topic:
            writer.write(raw.topic, log.decode(raw), log_time_ns=raw.log_time_ns)
    writer.close(TrialOutcome(status="complete"))
    return dst


def test_a_grip_force_model_reads_the_newest_measured_force(
    fill_log: Path, work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = sim_grip_checkpoint(work)
    est = Estimator.load(ckpt, threads=1)
    assert est.reads_grip_force and est.info.config.tactile_inputs == 28
    pipe = Pipeline(est, target_ml=None, plans=GraspPlans.around(4.0))
    held = differs = 0
    for _, step in play(open_log(fill_log)):
        if step is None:
            continue
        d = pipe.step(step)
        if step.phase not in HELD_PHASES:
            continue
        held += 1
        assert math.isfinite(step.grip_force_n)
        expected, _ = predict(
            est.model, est.info, None, d.step.tactile_ut, grip_force_n=step.grip_force_n
        )
        assert d.estimate.volume_ml == expected
        other, _ = predict(
            est.model, est.info, None, d.step.tactile_ut, grip_force_n=step.grip_force_n + 2
        )
        differs += other != expected
    assert held > 10 and differs > held // 2
    bare = _without(fill_log, work / "no_gripper.mcap", T.GRIPPER_STATE)
    assert replay_main([str(bare), "--model", str(ckpt), "--threads", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"no messages on {T.GRIPPER_STATE}" in err, err


class _Recorder:
    def __init__(self) -> None:
        self.kwargs: list[dict] = []

    def __call__(self, model, info, image, tactile, **kwargs):
        self.kwargs.append(kwargs)
        return 42.0, None


def test_the_grip_force_reaches_predict_only_for_models_that_read_it(
    tared: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    est = Estimator.load(tared, threads=1)
    fake = _Recorder()
    monkeypatch.setattr(estimator_module, "predict", fake)
    base = np.zeros(27, np.float32)
    est.estimate(None, np.zeros(27, np.float32), input_time_ns=0, baseline_ut=base, grip_force_n=3)
    assert "grip_force_n" not in fake.kwargs[-1]
    assert fake.kwargs[-1]["baseline_ut"] is base
    est.info = replace(est.info, config=replace(est.info.config, tactile_inputs=28))
    est.estimate(None, np.zeros(27, np.float32), input_time_ns=0, baseline_ut=base, grip_force_n=3)
    assert fake.kwargs[-1]["grip_force_n"] == 3.0


def test_a_grip_force_model_is_refused_where_predict_cannot_take_the_force(
    tared: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    info = Estimator.load(tared, threads=1).info
    info = replace(info, config=replace(info.config, tactile_inputs=28))
    monkeypatch.setattr(estimator_module, "_predict_keywords", lambda: {"baseline_ut"})
    with pytest.raises(CheckpointError, match="reads the grip force"):
        estimator_module._check_info(tared, info)


def test_a_closed_loop_fill_feeds_the_grip_force_a_replay_would(work: Path) -> None:
    # The simulator publishes a step's gripper state just after its tactile frame: the live
    # step must take the state published before the frame, as the player does.
    ckpt = sim_grip_checkpoint(work)
    out = work / "grip_fills"
    argv = [
        "--model", str(ckpt), "--target", "40", "--flow-ml-s", "10", "--hold-s", "0.3",
        "--out", str(out), "--threads", "1", "--seed", "5",
    ]  # fmt: skip
    assert fill_main(argv) in FILLED
    live_log = out / "fill_0000.mcap"
    replayed = work / "grip_replayed.mcap"
    argv = [str(live_log), "--model", str(ckpt), "--out", str(replayed), "--threads", "1"]
    assert replay_main(argv) == 0
    live = {
        m.message.input_time_ns: m.message.volume_ml
        for m in open_log(live_log).messages([T.ESTIMATE])
    }
    again = {
        m.message.input_time_ns: m.message.volume_ml
        for m in open_log(replayed).messages([T.ESTIMATE])
    }
    assert len(live) > 10
    assert {t: again[t] for t in live} == pytest.approx(live, rel=1e-5, abs=1e-4)


def test_a_fill_without_a_baseline_for_a_tared_model_ends_in_one_line(
    tared: Path, work: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # As if the rig's approach had given no tactile frame: the loop observes none.
    from replay import fill

    original = fill.ClosedLoop.sink

    def deaf(self, topic, log_time_ns, publish_time_ns, message):
        if topic != T.TACTILE:
            original(self, topic, log_time_ns, publish_time_ns, message)

    monkeypatch.setattr(fill.ClosedLoop, "sink", deaf)
    out = work / "no_baseline_fills"
    argv = ["--model", str(tared), "--target", "40", "--runs", "2", "--out", str(out)]
    assert fill_main([*argv, "--threads", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no pre-contact baseline" in err, err
    log = open_log(out / "fill_0000.mcap")  # kept, closed as incomplete, the pump off
    assert log.status == "incomplete"
    assert not list(log.messages([T.ESTIMATE]))
    pump = [m.message.on for m in log.messages([T.PUMP_STATE])]
    assert pump and pump[-1] is False
    assert not (out / "fill_0001.mcap").exists()
