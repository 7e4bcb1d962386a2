"""A batched replay (estimates of many steps per network call) against one step at a time: the
same estimates, to float precision, and the same decisions, on simulated logs with read glitches
in the skin's frames, a camera slower than the skin, and models on images, on the tared tactile
input and on the grip force. The image models run in float32 (batched and single results agree
to its last bits) and in int8 (activations quantised with the checkpoint's fixed scales); the
others on the default runtime (bf16 where the CPU has it: a batch runs other kernels, agreeing
to bf16's precision)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import simplejpeg
import torch

from recorder.writer import TrialWriter
from replay.cli import replay_main
from replay.controllers import GraspPlans
from replay.estimator import Estimate, Estimator
from replay.filters import FilterConfig
from replay.pipeline import HELD_PHASES, Decision, Pipeline, StepInputs
from replay.player import play
from replay.replayer import BATCH_STEPS, ReplayResult, replay_log
from schemas import topics as T
from schemas.log import open_log
from schemas.metadata import TrialOutcome
from schemas.tactile import BASELINE_PHASE
from tests.support.replay import (
    sim_grip_checkpoint,
    sim_tactile_checkpoint,
    tared_checkpoint,
    tiny_checkpoint,
    with_interval,
)
from tests.support.training import one_thread  # noqa: F401  (one torch thread in this module)
from training.checkpoint import load_checkpoint, save_checkpoint
from training.inference import model_image

GLITCH_UT = 250.0
"""A read glitch: one channel jumps by this much for one frame (schemas.tactile.despike)."""


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("batched")


def _rewrite(src: Path, dst: Path, *, glitches: int, camera_every: int = 1) -> Path:
    """A copy of a log with a read glitch on one channel of ``glitches`` tactile frames of the
    held part (and one of the approach), and only every ``camera_every``-th camera frame (a
    camera slower than the skin: several steps share a frame)."""
    log = open_log(src)
    steps = [s for _, s in play(log) if s is not None]
    held = [s.time_ns for s in steps if s.phase in HELD_PHASES]
    approach = [s.time_ns for s in steps if s.phase == BASELINE_PHASE]
    hit = set(held[5 :: len(held) // glitches][:glitches]) | set(approach[3:4])
    writer = TrialWriter(dst, log.metadata, topics=list(log.channels), fsync=False)
    cameras = 0
    for raw in log.raw:
        msg = log.decode(raw)
        if raw.topic == T.CAMERA:
            cameras += 1
            if (cameras - 1) % camera_every:
                continue
        if raw.topic == T.TACTILE and raw.log_time_ns in hit:
            flux = list(msg.flux_ut)
            flux[7] += GLITCH_UT
            del msg.flux_ut[:]
            msg.flux_ut.extend(flux)
        writer.write(raw.topic, msg, log_time_ns=raw.log_time_ns)
    writer.close(TrialOutcome(status="complete"))
    return dst


def _replay(
    log: Path, est: Estimator, *, batch: int, filtered: bool
) -> tuple[ReplayResult, Pipeline, list[Decision]]:
    """Replay ``log`` with ``batch``; also every decision the pipeline made, in order."""
    opened = open_log(log)
    pipe = Pipeline(
        est,
        target_ml=opened.metadata.target_volume_ml,
        plans=GraspPlans.around(4.0),
        filter_config=FilterConfig() if filtered else None,
    )
    decisions: list[Decision] = []
    decide = pipe.decide

    def recording(inputs: StepInputs, estimate: Estimate) -> Decision:
        decisions.append(decide(inputs, estimate))
        return decisions[-1]

    pipe.decide = recording  # type: ignore[method-assign]
    return replay_log(opened, pipe, batch=batch), pipe, decisions


def _tolerance(est: Estimator) -> dict[str, float]:
    """What one network call on a batch may differ by from calls on one observation each: the
    last bits of float32, or of bf16 (8 bits of mantissa: other kernels for other shapes)."""
    return {"rtol": 1e-2, "atol": 1e-3} if "bf16" in est.runtime else {"rtol": 1e-5, "atol": 1e-5}


def _close(a: object, b: object, tol: dict[str, float]) -> None:
    np.testing.assert_allclose(
        np.asarray(b, dtype=np.float64), np.asarray(a, dtype=np.float64), equal_nan=True, **tol
    )


def _assert_same(log: Path, est: Estimator, *, filtered: bool = True, batch: int = 8) -> None:
    """One step at a time and ``batch`` steps per call: the same steps (despiked frames
    included), estimates, class probabilities, intervals, filtered volumes and decisions."""
    one, pipe_one, seen_one = _replay(log, est, batch=1, filtered=filtered)
    many, pipe_many, seen_many = _replay(log, est, batch=batch, filtered=filtered)
    assert one.batch == 1 and many.batch == batch
    assert len(seen_one) == len(seen_many) == len(one.times_ns)
    ran, tol = 0, _tolerance(est)
    for a, b in zip(seen_one, seen_many, strict=True):
        assert (b.step.index, b.step.time_ns, b.step.phase) == (
            a.step.index,
            a.step.time_ns,
            a.step.phase,
        )
        np.testing.assert_array_equal(b.step.tactile_ut, a.step.tactile_ut)
        assert math.isnan(b.estimate.volume_ml) == math.isnan(a.estimate.volume_ml)
        ran += not math.isnan(a.estimate.volume_ml)
        assert (b.estimate.latency_ns > 0) == (a.estimate.latency_ns > 0)
        for x, y in (
            (a.estimate.volume_ml, b.estimate.volume_ml),
            (a.estimate.low_ml, b.estimate.low_ml),
            (a.estimate.high_ml, b.estimate.high_ml),
            (a.filtered_ml, b.filtered_ml),
            (a.control_ml, b.control_ml),
        ):
            _close(x, y, tol)
        pa, pb = a.estimate.class_probabilities, b.estimate.class_probabilities
        assert (pa is None) == (pb is None)
        if pa is not None:
            _close(pa, pb, tol)
        assert (b.pump_command, b.plan_change, b.plan) == (a.pump_command, a.plan_change, a.plan)
    assert ran > 20
    assert many.stop_time_ns == one.stop_time_ns
    assert many.plan_changes == one.plan_changes
    assert (many.baseline_frames, many.baseline_short) == (one.baseline_frames, one.baseline_short)
    assert pipe_many.glitches == pipe_one.glitches


def test_an_image_model_batched_matches_one_step_at_a_time(fill_log: Path, work: Path) -> None:
    log = _rewrite(fill_log, work / "glitched.mcap", glitches=3)
    est = Estimator.load(
        with_interval(tiny_checkpoint(work), work / "i.ckpt", 6.0), threads=1, runtime="fp32"
    )
    assert est.uses_image and est.uses_tactile
    _assert_same(log, est)
    _, pipe, _ = _replay(log, est, batch=8, filtered=True)
    assert pipe.glitches >= 3  # the glitches reached the despiking, in both paths


def test_an_int8_model_batched_matches_one_step_at_a_time(fill_log: Path, work: Path) -> None:
    model, info = load_checkpoint(tiny_checkpoint(work))
    frames = [bytes(m.message.data) for m in open_log(fill_log).messages([T.CAMERA])][::10]
    path = work / "int8.ckpt"
    save_checkpoint(
        path, model, info, calibration=torch.stack([model_image(f, info) for f in frames])
    )
    est = Estimator.load(path, threads=1)
    assert est.runtime == "int8"
    _assert_same(_rewrite(fill_log, work / "glitched8.mcap", glitches=3), est)


def test_each_camera_frame_is_decoded_once_when_steps_share_it(
    fill_log: Path, work: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    log = _rewrite(fill_log, work / "slow-camera.mcap", glitches=1, camera_every=6)
    est = Estimator.load(tiny_checkpoint(work), threads=1, runtime="fp32")
    _assert_same(log, est, filtered=False, batch=5)
    torch.set_num_threads(2)  # the frames of a batch preprocessed on two threads
    try:
        _assert_same(log, est, filtered=False, batch=7)
    finally:
        torch.set_num_threads(1)
    calls = 0
    decode = simplejpeg.decode_jpeg

    def counting(*args, **kwargs):  # type: ignore[no-untyped-def]
        nonlocal calls
        calls += 1
        return decode(*args, **kwargs)

    monkeypatch.setattr(simplejpeg, "decode_jpeg", counting)
    result, _, _ = _replay(log, est, batch=5, filtered=False)
    frames = {s.image_time_ns for _, s in play(open_log(log)) if s and s.phase in HELD_PHASES}
    ran = int(np.isfinite(result.estimate_ml).sum())
    assert calls == len(frames) < ran  # a frame shared by several steps: decoded once


def test_a_tared_model_batched_matches_one_step_at_a_time(work: Path) -> None:
    raw = sim_tactile_checkpoint(work)
    tared = tared_checkpoint(raw, raw.parent / "dataset", work / "tared.ckpt")
    log = _rewrite(
        sorted((raw.parent / "raw").glob("*.mcap"))[0], work / "tared-glitched.mcap", glitches=4
    )
    est = Estimator.load(tared, threads=1)
    assert est.needs_baseline and not est.uses_image
    _assert_same(log, est)
    _assert_same(log, est, filtered=False, batch=32)


def test_a_grip_force_model_batched_matches_one_step_at_a_time(work: Path) -> None:
    ckpt = sim_grip_checkpoint(work)
    log = sorted((sim_tactile_checkpoint(work).parent / "raw").glob("*.mcap"))[1]
    est = Estimator.load(ckpt, threads=1)
    assert est.reads_grip_force
    _assert_same(log, est, batch=3)


def test_vt_replay_batched_and_one_by_one_say_the_same(fill_log: Path, work: Path) -> None:
    ckpt = tiny_checkpoint(work)
    out = {}
    for batch in ("1", "default"):
        summary = work / f"summary-{batch}.json"
        estimates = work / f"est-{batch}.mcap"
        args = [str(fill_log), "--model", str(ckpt), "--filter", "--threads", "1"]
        args += [] if batch == "default" else ["--batch", batch]
        assert replay_main([*args, "--json", str(summary), "--out", str(estimates), "-q"]) == 0
        s = json.loads(summary.read_text())
        assert s["batch"] == (BATCH_STEPS if batch == "default" else int(batch))
        logged = [
            (m.log_time_ns, m.message.volume_ml, m.message.filtered_volume_ml)
            for m in open_log(estimates).messages([T.ESTIMATE])
        ]
        out[batch] = (s, logged)
    (one, logged_one), (many, logged_many) = out["1"], out["default"]
    for key in ("steps", "stable_steps", "stop_time_s", "plan_changes", "target_ml"):
        assert many[key] == one[key], key
    for key in ("mae_ml", "filtered_mae_ml", "stop_estimate_ml"):
        assert (one[key] is None) == (many[key] is None)
        if one[key] is not None:
            assert math.isclose(many[key], one[key], rel_tol=1e-2, abs_tol=1e-3), key
    assert [t for t, *_ in logged_many] == [t for t, *_ in logged_one]
    np.testing.assert_allclose(
        [v for _, *v in logged_many], [v for _, *v in logged_one], rtol=1e-2, atol=1e-3
    )


def test_a_replay_reads_the_log_once(
    fill_log: Path, work: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    est = Estimator.load(tiny_checkpoint(work), threads=1)
    log = open_log(fill_log)
    reads: list[object] = []
    messages = type(log).messages

    def counting(self, topics=None):  # type: ignore[no-untyped-def]
        reads.append(topics)
        return messages(self, topics)

    monkeypatch.setattr(type(log), "messages", counting)
    pipe = Pipeline(est, target_ml=None, plans=GraspPlans.around(4.0))
    result = replay_log(log, pipe)
    assert reads == [None]  # one pass over every message: steps, ground truth and events
    assert result.stable.any() and np.isfinite(result.ground_truth_ml).any()
