"""The grip force a model reads: the window mean, the same offline and live."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.grip import GRIP_WINDOW_S, GripWindow, check_window, grip_window_means


def _readings(seed: int, n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    times = np.cumsum(rng.integers(20_000_000, 180_000_000, n)).astype(np.int64)
    forces = 4.0 + 0.05 * rng.standard_normal(n)
    forces[rng.random(n) < 0.05] = np.nan  # a dropped read
    return times, forces


@pytest.mark.parametrize("window_s", [0.0, 0.25, GRIP_WINDOW_S, 2.0])
def test_the_live_window_gives_the_labelers_values(window_s: float) -> None:
    times, forces = _readings(1)
    at = np.sort(np.random.default_rng(2).integers(0, int(times[-1]) + 10**9, 300))
    offline = grip_window_means(times, forces, at, window_s)
    live = GripWindow(window_s)
    got, k = [], 0
    for t in at:
        while k < len(times) and times[k] <= t:
            live.add(int(times[k]), float(forces[k]))
            k += 1
        got.append(live.value(int(t)))
    np.testing.assert_array_equal(np.array(got), offline)
    assert np.isnan(offline[at <= times[0]]).all()  # nothing read before
    assert np.isfinite(offline[at > times[np.isfinite(forces)].min()]).all()


def test_the_window_averages_the_readings_in_it_and_zero_is_the_newest() -> None:
    s = 1_000_000_000
    times = np.array([0, s // 10, 2 * s // 10, 3 * s // 10, 9 * s // 10], dtype=np.int64)
    forces = np.array([1.0, 2.0, 3.0, np.nan, 5.0])
    at = np.array([3 * s // 10 + 1, 7 * s // 10, 9 * s // 10, 20 * s])
    np.testing.assert_array_equal(
        grip_window_means(times, forces, at, 0.5), [2.0, 3.0, 3.0, 5.0]
    )  # [t - 0.5 s, t): just after 0.3 s the three finite readings; at 0.7 s and 0.9 s none
    # (0.3 s is a dropped read, 0.9 s not before 0.9 s) nor at 2 s: the newest finite one before
    np.testing.assert_array_equal(grip_window_means(times, forces, at, 0.0), [3.0, 3.0, 3.0, 5.0])
    # unsorted readings give the same values
    order = np.array([4, 2, 0, 3, 1])
    np.testing.assert_array_equal(
        grip_window_means(times[order], forces[order], at, 0.5),
        grip_window_means(times, forces, at, 0.5),
    )


def test_the_window_averages_out_the_readings_noise() -> None:
    rng = np.random.default_rng(5)
    times = np.arange(0, 60 * 10**9, 100_000_000, dtype=np.int64)  # 10 Hz for a minute
    forces = 4.0 + 0.05 * rng.standard_normal(len(times))
    at = times[10:]
    newest = grip_window_means(times, forces, at, 0.0)
    mean = grip_window_means(times, forces, at, GRIP_WINDOW_S)
    assert np.std(mean - 4.0) < 0.6 * np.std(newest - 4.0)  # 5 readings: 1/sqrt(5) = 0.45


@pytest.mark.parametrize("bad", [-0.1, 10.5, math.nan, math.inf])
def test_a_window_out_of_range_is_refused(bad: float) -> None:
    with pytest.raises(ValueError, match="grip window"):
        check_window(bad)
    with pytest.raises(ValueError, match="grip window"):
        GripWindow(bad)
