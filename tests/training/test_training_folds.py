"""Cross-validation splits: grouped folds never share a trial; the random split does."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.errors import ConfigError, DatasetError
from training.folds import grouped_folds, make_folds, random_folds


@st.composite
def trials(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, int]:
    k = draw(st.integers(2, 5))
    n_trials = draw(st.integers(k, 30))
    sizes = draw(st.lists(st.integers(1, 12), min_size=n_trials, max_size=n_trials))
    volumes = draw(st.lists(st.floats(0, 150), min_size=n_trials, max_size=n_trials))
    ids = np.concatenate([[f"t{i}"] * s for i, s in enumerate(sizes)]).astype(object)
    vols = np.concatenate([[v] * s for v, s in zip(volumes, sizes, strict=True)])
    order = np.random.default_rng(draw(st.integers(0, 99))).permutation(
        len(ids)
    )  # interleaved rows
    return ids[order], vols[order], k


@settings(max_examples=60, deadline=None)
@given(trials(), st.integers(0, 10))
def test_grouped_folds_never_share_a_trial_and_cover_every_row_once(
    case: tuple[np.ndarray, np.ndarray, int], seed: int
) -> None:
    ids, vols, k = case
    folds = grouped_folds(ids, vols, k=k, seed=seed)
    assert len(folds) == k
    tested = np.concatenate([f.test for f in folds])
    assert sorted(tested.tolist()) == list(range(len(ids)))
    for f in folds:
        assert set(ids[f.train]).isdisjoint(ids[f.test])
        assert sorted(np.concatenate([f.train, f.test]).tolist()) == list(range(len(ids)))
        assert len(set(ids[f.test])) >= len(set(ids)) // k  # trials dealt out evenly


def test_grouped_folds_spread_the_volume_range_and_depend_on_the_seed() -> None:
    ids = np.repeat([f"t{i}" for i in range(30)], 5).astype(object)
    vols = np.repeat(np.linspace(0, 150, 30), 5)
    folds = grouped_folds(ids, vols, k=3, seed=0)
    for f in folds:  # stratified: each fold spans low and high volumes
        assert vols[f.test].min() <= 15 and vols[f.test].max() >= 135
    other = grouped_folds(ids, vols, k=3, seed=1)
    assert any(not np.array_equal(a.test, b.test) for a, b in zip(folds, other, strict=True))
    assert all(
        np.array_equal(a.test, b.test)
        for a, b in zip(folds, grouped_folds(ids, vols, k=3, seed=0), strict=True)
    )


def test_the_random_split_puts_frames_of_one_trial_on_both_sides() -> None:
    ids = np.repeat([f"t{i}" for i in range(6)], 10).astype(object)
    folds = make_folds("random", ids, np.zeros(len(ids)), k=3, seed=0)
    assert sorted(np.concatenate([f.test for f in folds]).tolist()) == list(range(60))
    assert any(not set(ids[f.train]).isdisjoint(ids[f.test]) for f in folds)
    assert len(random_folds(10, k=3, seed=0)[0].test) == 4


def test_impossible_splits_say_why() -> None:
    ids = np.array(["a", "a", "b"], dtype=object)
    with pytest.raises(DatasetError, match="2 trials cannot make 3 grouped folds"):
        grouped_folds(ids, np.zeros(3), k=3, seed=0)
    with pytest.raises(ConfigError, match="at least 2 folds"):
        grouped_folds(ids, np.zeros(3), k=1, seed=0)
    with pytest.raises(ConfigError, match="--split"):
        make_folds("by-volume", ids, np.zeros(3), k=2, seed=0)  # type: ignore[arg-type]
