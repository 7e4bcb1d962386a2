"""The labeling rules in isolation: 10 ml bins, nearest-frame pairing, ground truth, filters."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labeling.align import UNPAIRED, pair_nearest
from labeling.config import LabelConfig
from labeling.contract import fit_image, label_to_centre_ml, n_classes, volume_to_label
from labeling.filters import near_events
from labeling.groundtruth import PumpTrace, Samples, ground_truth, pump_added_ml
from labeling.stats import ChannelStats, merge_all
from schemas.errors import ConfigError, LogError
from schemas.events import EventMark, stable_window

MS = 1_000_000
S = 1_000_000_000


def _paper_label(volume_ml: float, max_volume_ml: float) -> int:
    """The rule in exact arithmetic: class k holds (10k, 10k + 10], class 0 also holds 0."""
    v = Fraction(volume_ml)
    k = 0
    while v > 10 * (k + 1):
        k += 1
    return min(k, n_classes(max_volume_ml) - 1)


# -- labels -----------------------------------------------------------------------------------


def test_paper_integer_bins() -> None:
    # "0-10 ml is class 0, 11-20 ml class 1, ..."
    assert [volume_to_label(v, 150) for v in (0, 1, 10)] == [0, 0, 0]
    assert [volume_to_label(v, 150) for v in (11, 15, 20)] == [1, 1, 1]
    assert [volume_to_label(v, 150) for v in (21, 30, 141, 150)] == [2, 2, 14, 14]
    assert n_classes(150) == 15
    assert n_classes(155) == 16


@pytest.mark.parametrize("max_volume_ml", [100.0, 150.0, 155.0, 300.0])
def test_every_bin_edge(max_volume_ml: float) -> None:
    top = n_classes(max_volume_ml) - 1
    for k in range(1, n_classes(max_volume_ml) + 2):
        edge = 10.0 * k
        below, above = math.nextafter(edge, -math.inf), math.nextafter(edge, math.inf)
        assert volume_to_label(below, max_volume_ml) == min(k - 1, top)
        assert volume_to_label(edge, max_volume_ml) == min(k - 1, top), edge
        assert volume_to_label(above, max_volume_ml) == min(k, top), edge


@given(
    volume=st.floats(min_value=-5.0, max_value=400.0, allow_nan=False),
    max_volume=st.sampled_from([50.0, 100.0, 150.0, 155.0, 200.0]),
)
def test_label_matches_exact_rule(volume: float, max_volume: float) -> None:
    label = volume_to_label(volume, max_volume)
    assert label == _paper_label(volume, max_volume)
    assert 0 <= label < n_classes(max_volume)


@given(k=st.integers(0, 200), offset=st.sampled_from([-1, 0, 1]))
def test_label_at_edges_property(k: int, offset: int) -> None:
    edge = 10.0 * k
    volume = edge if offset == 0 else math.nextafter(edge, offset * math.inf)
    assert volume_to_label(volume, 2000.0) == _paper_label(volume, 2000.0)


def test_label_centre_inside_its_bin() -> None:
    for k in range(15):
        assert volume_to_label(label_to_centre_ml(k), 150) == k


def test_label_rejects_non_finite() -> None:
    with pytest.raises(ValueError, match="not finite"):
        volume_to_label(float("nan"), 150)


# -- alignment --------------------------------------------------------------------------------


def _brute_pairs(tactile: list[int], camera: list[int], tol: int) -> list[int]:
    out = []
    for t in tactile:
        best, best_d = UNPAIRED, None
        for i, c in enumerate(camera):
            d = abs(c - t)
            if d <= tol and (best_d is None or d < best_d):
                best, best_d = i, d
        out.append(best)
    return out


@settings(max_examples=300)
@given(
    camera=st.lists(st.integers(0, 2_000), max_size=40).map(sorted),
    tactile=st.lists(st.integers(-100, 2_100), max_size=40),
    tol=st.integers(0, 200),
)
def test_pairing_is_nearest_within_tolerance(
    camera: list[int], tactile: list[int], tol: int
) -> None:
    got = pair_nearest(np.array(tactile), np.array(camera), tolerance_ns=tol)
    assert got.shape == (len(tactile),)  # one answer per frame: none dropped, none doubled
    assert got.tolist() == _brute_pairs(tactile, camera, tol)


def test_pairing_tie_takes_earlier_frame() -> None:
    got = pair_nearest(np.array([10, 20]), np.array([5, 15, 15, 25]), tolerance_ns=5)
    assert got.tolist() == [0, 1]


@given(
    camera_period=st.integers(30 * MS, 36 * MS),
    jitter=st.integers(0, 3 * MS),
    offset=st.integers(0, 100 * MS),
    seed=st.integers(0, 1000),
)
def test_pairing_at_nominal_rates_never_reuses_a_frame(
    camera_period: int, jitter: int, offset: int, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    camera = np.arange(0, 5 * S, camera_period) + rng.integers(-jitter, jitter + 1, 1)
    camera.sort()
    tactile = np.arange(0, 5 * S, 100 * MS) + offset
    got = pair_nearest(tactile, camera, tolerance_ns=49 * MS)
    paired = got[got != UNPAIRED]
    assert len(set(paired.tolist())) == paired.size
    assert np.all(np.abs(camera[paired] - tactile[got != UNPAIRED]) <= 49 * MS)


def test_pairing_empty_and_unsorted() -> None:
    assert pair_nearest(np.array([1, 2]), np.array([]), tolerance_ns=5).tolist() == [-1, -1]
    with pytest.raises(ValueError, match="sorted"):
        pair_nearest(np.array([1]), np.array([3, 1]), tolerance_ns=5)


# -- ground truth -----------------------------------------------------------------------------

_NONE = Samples(np.array([], np.int64), np.array([]))
_NO_PUMP = PumpTrace(np.array([], np.int64), np.array([], bool), np.array([]))


def _truth(time_ns: np.ndarray, **kw: object) -> tuple[np.ndarray, str, str]:
    args: dict[str, object] = {
        "scenario": "static",
        "premeasured_ml": None,
        "final_measured_ml": None,
        "simulator": _NONE,
        "scale": _NONE,
        "pump_integral": _NONE,
        "pump": _NO_PUMP,
        "end_ns": int(time_ns.max(initial=0)),
        "path": "t.mcap",
    }
    args.update(kw)
    gt = ground_truth(time_ns, **args)  # type: ignore[arg-type]
    return gt.volume_ml, gt.source, gt.note


def test_simulator_stream_interpolated_and_preferred() -> None:
    sim = Samples(np.array([0, 100, 200]), np.array([10.0, 20.0, 40.0]))
    v, source, _ = _truth(np.array([-5, 0, 50, 150, 300]), simulator=sim, premeasured_ml=99.0)
    assert source == "simulator"
    assert v.tolist() == [10.0, 10.0, 15.0, 30.0, 40.0]


def test_static_premeasured_constant() -> None:
    v, source, _ = _truth(np.array([0, 5]), premeasured_ml=33.5)
    assert (source, v.tolist()) == ("premeasured", [33.5, 33.5])


def test_static_without_any_truth_is_an_error() -> None:
    with pytest.raises(LogError, match="no labels"):
        _truth(np.array([0]))


def test_pump_integral_piecewise_constant() -> None:
    # On at 1 s at 2 ml/s, flow changed to 4 ml/s at 2 s, off at 3 s.
    pump = PumpTrace(
        np.array([0, 1 * S, 2 * S, 3 * S]),
        np.array([False, True, True, False]),
        np.array([2.0, 2.0, 4.0, 4.0]),
    )
    got = pump_added_ml(pump, np.array([-S, 0, S, S + S // 2, 2 * S, 2 * S + S // 2, 3 * S, 9 * S]))
    assert got.tolist() == pytest.approx([0, 0, 0, 1, 2, 4, 6, 6])


def test_fill_pump_integral_rescaled_to_final_measured() -> None:
    pump = PumpTrace(np.array([1 * S, 3 * S]), np.array([True, False]), np.array([5.0, 5.0]))
    times = np.array([0, 2 * S, 3 * S, 4 * S])
    v, source, note = _truth(
        times,
        scenario="fill",
        premeasured_ml=20.0,
        final_measured_ml=41.0,  # the pump says +10 ml, the scale +21 ml
        pump=pump,
        end_ns=4 * S,
    )
    assert source == "pump_integral" and note == ""
    assert v.tolist() == pytest.approx([20.0, 30.5, 41.0, 41.0])


def test_fill_without_final_volume_is_noted() -> None:
    pump = PumpTrace(np.array([0]), np.array([True]), np.array([1.0]))
    v, _, note = _truth(np.array([2 * S]), scenario="fill", pump=pump, end_ns=2 * S)
    assert v.tolist() == pytest.approx([2.0])
    assert "0 ml assumed" in note and "not rescaled" in note


def test_fill_scale_samples_preferred_over_pump() -> None:
    scale = Samples(np.array([0, 10]), np.array([1.0, 3.0]))
    pump = PumpTrace(np.array([0]), np.array([True]), np.array([1.0]))
    v, source, _ = _truth(np.array([5]), scenario="fill", scale=scale, pump=pump)
    assert (source, v.tolist()) == ("scale", [2.0])


# -- filters ----------------------------------------------------------------------------------


def _phases(*names_at: tuple[str, int]) -> list[EventMark]:
    return [EventMark(t, "phase", name) for name, t in names_at]


def test_stable_window_from_hold_plus_settle_to_release() -> None:
    events = _phases(("lift", 0), ("hold", 10 * S), ("fill", 12 * S), ("release", 20 * S))
    w = stable_window(events, settle_ns=S // 2)
    assert w is not None and (w.start_ns, w.end_ns) == (10 * S + S // 2, 20 * S)
    inside = w.contains(np.array([10 * S, 10 * S + S // 2, 20 * S - 1, 20 * S]))
    assert inside.tolist() == [False, True, True, False]


def test_stable_window_closed_by_fault_or_open_when_cut_short() -> None:
    events = [*_phases(("hold", 0)), EventMark(3 * S, "fault")]
    w = stable_window(events, settle_ns=0)
    assert w is not None and w.end_ns == 3 * S
    w = stable_window(_phases(("lift", 0), ("hold", S)), settle_ns=0)
    assert w is not None and w.end_ns is None
    assert stable_window(_phases(("approach", 0), ("lift", S)), settle_ns=0) is None


def test_near_events_inclusive_window() -> None:
    events = [EventMark(10 * S, "slip"), EventMark(0, "deformation")]
    times = np.array([9 * S, 9 * S + 1, 10 * S, 11 * S, 11 * S + 1])
    got = near_events(times, events, kind="slip", window_ns=S)
    assert got.tolist() == [True, True, True, True, False]
    assert not near_events(times, [], kind="slip", window_ns=S).any()


# -- statistics, images, config ------------------------------------------------------------------


@given(
    sizes=st.lists(st.integers(0, 20), min_size=1, max_size=6),
    seed=st.integers(0, 10_000),
)
def test_merged_stats_equal_whole(sizes: list[int], seed: int) -> None:
    rng = np.random.default_rng(seed)
    parts = [rng.normal(50, 20, (n, 27)).astype(np.float32) for n in sizes]
    whole = np.concatenate(parts)
    merged = merge_all(ChannelStats.of(p) for p in parts)
    assert merged.n == whole.shape[0]
    if merged.n:
        assert np.allclose(merged.mean, whole.astype(np.float64).mean(axis=0), rtol=1e-12)
        assert np.allclose(merged.std, whole.astype(np.float64).std(axis=0), rtol=1e-9)


def test_fit_image_crop_keeps_centre_and_squash_keeps_all() -> None:
    frame = np.zeros((480, 640, 3), np.uint8)
    frame[:, :80] = 255  # a white band at the left edge, outside the central square
    frame[200:280, 280:360] = 128  # something in the middle
    crop = fit_image(frame, size=(256, 256), fit="crop")
    squash = fit_image(frame, size=(256, 256), fit="squash")
    assert crop.shape == squash.shape == (256, 256, 3)
    assert crop[:, :10].max() == 0 and squash[:, :10].min() == 255
    assert crop[128, 128, 0] == 128 and squash[128, 128, 0] == 128
    with pytest.raises(ValueError, match="image fit"):
        fit_image(frame, fit="stretch")


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("tolerance_ms", 0.0, "tolerance"),
        ("events", "drop", "--events"),
        ("jobs", 0, "--jobs"),
        ("settle_s", -1.0, "--settle-s"),
        ("max_volume_ml", -3.0, "--max-volume-ml"),
        ("image_roi", "cup", "--image-roi"),
    ],
)
def test_config_errors_say_how_to_fix(field: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        LabelConfig(**{field: value}).validate()  # type: ignore[arg-type]


def test_output_key_ignores_jobs_only() -> None:
    base = LabelConfig()
    assert LabelConfig(jobs=4).output_key() == base.output_key()
    assert LabelConfig(tolerance_ms=20).output_key() != base.output_key()
    assert LabelConfig(events="exclude").output_key() != base.output_key()
