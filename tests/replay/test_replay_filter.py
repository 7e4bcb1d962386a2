"""The causal volume filter: causality, what it gains on a noisy fill, the known pump state."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from replay.filters import FilterConfig, VolumeKalman, filter_series

PERIOD_NS = 100_000_000  # 10 Hz tactile steps


def _fill_ramp(seed: int, *, flow_ml_s: float = 5.0, noise_ml: float = 6.0):
    """3 s at 20 ml, 14 s of filling at ``flow_ml_s`` (pump delivering 10% less than
    commanded), 3 s settled; single-step estimates with Gaussian noise."""
    rng = np.random.default_rng(seed)
    n = 200
    t = np.arange(n) * PERIOD_NS
    pump = (t >= 3e9) & (t < 17e9)
    true_rate = 0.9 * flow_ml_s
    truth = 20.0 + np.cumsum(np.where(np.roll(pump, 1), true_rate * 0.1, 0.0))
    z = truth + rng.normal(0.0, noise_ml, n)
    return t, truth, z, pump, np.full(n, flow_ml_s)


@pytest.mark.parametrize("seed", range(5))
def test_filter_reduces_the_error_on_a_noisy_fill(seed: int) -> None:
    t, truth, z, pump, flow = _fill_ramp(seed)
    filtered = filter_series(z, t, pump, flow)
    rmse_raw = float(np.sqrt(np.mean((z - truth) ** 2)))
    rmse_filtered = float(np.sqrt(np.mean((filtered - truth) ** 2)))
    assert rmse_filtered < 0.6 * rmse_raw


def test_filter_tracks_the_fill_rate_and_knows_a_stopped_pump_adds_nothing() -> None:
    t, _, z, pump, flow = _fill_ramp(0, noise_ml=3.0)
    kf = VolumeKalman(FilterConfig())
    rates = []
    for zi, ti, ui, fi in zip(z, t, pump, flow, strict=True):
        kf.update(float(zi), time_ns=int(ti), pump_on=bool(ui), flow_ml_s=float(fi))
        rates.append(kf.rate_ml_s)
    rates_a = np.asarray(rates)
    filling = pump & (t > 8e9)
    assert np.mean(rates_a[filling]) == pytest.approx(4.5, abs=0.6)
    assert np.all(rates_a[~pump] == 0.0)


@settings(max_examples=40, deadline=None)
@given(
    z=st.lists(st.floats(min_value=0, max_value=150), min_size=4, max_size=30),
    cut=st.integers(min_value=1, max_value=29),
    future=st.floats(min_value=-100, max_value=400),
    data=st.data(),
)
def test_future_data_never_changes_past_outputs(
    z: list[float], cut: int, future: float, data: st.DataObject
) -> None:
    n = len(z)
    cut = min(cut, n - 1)
    t = np.arange(n) * PERIOD_NS
    pump = np.asarray(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    flow = np.full(n, 5.0)
    base = filter_series(np.asarray(z), t, pump, flow)
    changed = np.asarray(z, dtype=float)
    changed[cut:] = future
    pump2 = pump.copy()
    pump2[cut:] = ~pump2[cut:]
    other = filter_series(changed, t, pump2, flow)
    np.testing.assert_array_equal(base[:cut], other[:cut])


def test_nan_estimates_are_skipped_not_propagated() -> None:
    kf = VolumeKalman()
    assert math.isnan(kf.update(math.nan, time_ns=0, pump_on=False))
    assert kf.update(30.0, time_ns=1, pump_on=False) == 30.0
    assert kf.update(math.nan, time_ns=2 * PERIOD_NS, pump_on=False) == pytest.approx(30.0)


def test_time_going_backwards_is_an_error() -> None:
    kf = VolumeKalman()
    kf.update(10.0, time_ns=PERIOD_NS, pump_on=False)
    with pytest.raises(ValueError, match="backwards"):
        kf.update(10.0, time_ns=0, pump_on=False)


def test_bad_filter_parameters_are_refused() -> None:
    with pytest.raises(ValueError, match="measurement_sd_ml"):
        FilterConfig(measurement_sd_ml=0.0)
