"""The shared pipeline: estimates only once the cup is held, the filter's start, intervals."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from replay.controllers import GraspPlans
from replay.estimator import Estimate, Estimator
from replay.filters import FilterConfig, VolumeKalman
from replay.pipeline import FILL_PHASE, HELD_PHASES, Pipeline
from replay.player import Step, play
from schemas.log import open_log
from tests.support.replay import record_sim_fill, tiny_checkpoint, with_interval
from tests.support.training import one_thread  # noqa: F401  (one torch thread in this module)

PERIOD_NS = 100_000_000


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("pipeline")


@pytest.fixture(scope="module")
def fill_log(work: Path) -> Path:
    """An open-loop fill to 30 ml on the simulated rig, without its camera."""
    return record_sim_fill(work / "raw", seed=3, fill_to_ml=30, camera=False)


class _Counting:
    """An estimator that counts its calls and returns a fixed ramp (no model)."""

    uses_image = False
    uses_tactile = True
    needs_baseline = False
    reads_grip_force = False
    grip_window_s = 0.0
    model_id = "counting"

    def __init__(self, half_width: float | None = None) -> None:
        self.calls = 0
        self.interval_ml = half_width

    def interval(self, volume_ml: float) -> tuple[float, float]:
        if self.interval_ml is None or not math.isfinite(volume_ml):
            return math.nan, math.nan
        return max(volume_ml - self.interval_ml, 0.0), min(volume_ml + self.interval_ml, 150.0)

    def estimate(self, image, tactile, *, input_time_ns, **_kw) -> Estimate:
        self.calls += 1
        volume = 1.0 * self.calls
        return Estimate(volume, None, 1, input_time_ns, *self.interval(volume))


def test_nothing_is_estimated_or_driven_before_the_cup_is_held(fill_log: Path) -> None:
    est = _Counting()
    pipe = Pipeline(
        est,  # type: ignore[arg-type]
        target_ml=25.0,
        plans=GraspPlans.around(4.0),
        filter_config=FilterConfig(),
    )
    held = 0
    for _, step in play(open_log(fill_log)):
        if step is None:
            continue
        d = pipe.step(step)
        if step.phase in HELD_PHASES:
            held += 1
            assert d.estimated
            continue
        assert not d.estimated
        assert math.isnan(d.estimate.volume_ml) and d.estimate.latency_ns == 0
        assert math.isnan(d.filtered_ml) and math.isnan(d.control_ml)
        assert d.pump_command is None and d.plan_change is None
        assert held or d.plan is None  # no plan before the first held step
    assert held > 10 and est.calls == held


def _fill_steps(n: int, *, phase: str = FILL_PHASE) -> list[Step]:
    return [
        Step(i, i * PERIOD_NS, np.zeros(27, np.float32), None, None, True, 10.0, phase)
        for i in range(n)
    ]


def test_the_filter_starts_after_the_lift_has_settled() -> None:
    cfg = FilterConfig(start_after_s=1.0)
    est = _Counting()
    pipe = Pipeline(est, target_ml=None, plans=GraspPlans.around(4.0), filter_config=cfg)  # type: ignore[arg-type]
    decisions = [pipe.step(s) for s in _fill_steps(30)]
    for d in decisions[:10]:  # the first second of the fill: the single-step estimate
        assert math.isnan(d.filtered_ml) and d.control_ml == d.estimate.volume_ml
    # from 1 s on, the filter, started at the estimate of that step (not the earlier ones)
    kf = VolumeKalman(cfg)
    for d in decisions[10:]:
        expected = kf.update(
            d.estimate.volume_ml, time_ns=d.step.time_ns, pump_on=True, flow_ml_s=10
        )
        assert d.filtered_ml == expected and d.control_ml == d.filtered_ml
    assert decisions[10].filtered_ml == decisions[10].estimate.volume_ml


def test_a_later_fill_restarts_the_filter_and_its_settling_time() -> None:
    est = _Counting()
    pipe = Pipeline(est, target_ml=None, plans=GraspPlans.around(4.0), filter_config=FilterConfig())  # type: ignore[arg-type]
    steps = _fill_steps(15, phase="hold") + [
        Step(15 + i, (15 + i) * PERIOD_NS, np.zeros(27, np.float32), None, None, True, 10.0, "fill")
        for i in range(15)
    ]
    out = [pipe.step(s).filtered_ml for s in steps]
    assert np.isfinite(out[10:15]).all()
    assert np.isnan(out[15:25]).all() and np.isfinite(out[25:]).all()


def test_the_interval_comes_from_the_checkpoint_within_the_labelled_range(work: Path) -> None:
    ckpt = tiny_checkpoint(work, modality="tactile")
    plain = Estimator.load(ckpt, threads=1)
    assert plain.interval_ml is None and plain.interval_level is None
    e = plain.estimate(None, np.asarray(plain.info.tactile_mean, np.float32), input_time_ns=0)
    assert math.isnan(e.low_ml) and math.isnan(e.high_ml)
    est = Estimator.load(with_interval(ckpt, work / "i.ckpt", 10.0, 0.8), threads=1)
    assert est.interval_ml == 10.0 and est.interval_level == 0.8
    assert est.interval(50.0) == (40.0, 60.0)
    assert est.interval(4.0) == (0.0, 14.0)
    assert est.interval(145.0) == (135.0, 150.0)
    assert all(math.isnan(v) for v in est.interval(math.nan))
    e = est.estimate(None, np.asarray(est.info.tactile_mean, np.float32), input_time_ns=0)
    assert (e.low_ml, e.high_ml) == est.interval(e.volume_ml)


def test_the_pipeline_hands_the_interval_to_the_pump_law() -> None:
    est = _Counting(half_width=5.0)
    pipe = Pipeline(
        est,  # type: ignore[arg-type]
        target_ml=10.0,
        plans=GraspPlans.around(4.0),
        stop_rule="interval",
    )
    commands = [pipe.step(s).pump_command for s in _fill_steps(20)]
    # estimates 1, 2, 3, ...: the lower end (v - 5) reaches 10 ml at the 15th step
    assert commands.index(False) == 14
    assert pipe.pump is not None and pipe.pump.stopped_at_ml == 15.0
    assert (pipe.pump.stopped_at_low_ml, pipe.pump.stopped_at_high_ml) == (10.0, 20.0)


class _Swinging(_Counting):
    """A true ramp of 1 ml per step from 20 ml that swings 15 ml low for the second after the
    volume first passes 55 ml (a grip change moving the skin's reading)."""

    def estimate(self, image, tactile, *, input_time_ns, **_kw) -> Estimate:
        k = input_time_ns // PERIOD_NS
        volume = 20.0 + k - (15.0 if 36 <= k < 46 else 0.0)
        return Estimate(volume, None, 1, input_time_ns)


def test_while_the_skin_settles_the_pump_stops_on_the_volume_coasted_on_the_flow() -> None:
    # 10 ml/s = 1 ml per 100 ms step. The medium plan comes at step 35 (55 ml: 50 ml plus the
    # hysteresis); the swinging estimates that follow are not acted on, the coasted volume
    # (55 ml + 1 ml per step) reaches the 62 ml target at step 42, inside the settling second
    pipe = Pipeline(_Swinging(), target_ml=62.0, plans=GraspPlans.around(4.0))  # type: ignore[arg-type]
    decisions = [pipe.step(s) for s in _fill_steps(60)]
    changes = [(d.step.index, d.plan_change.name) for d in decisions if d.plan_change]
    assert changes == [(0, "light"), (35, "medium")]
    stop = next(d for d in decisions if d.pump_command is False)
    assert stop.step.index == 42
    assert stop.control_ml == pytest.approx(62.0)
    assert stop.estimate.volume_ml == pytest.approx(47.0)  # what acting on the skin would see
    assert all(d.pump_command for d in decisions[:42])
