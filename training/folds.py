"""Cross-validation splits: grouped by trial (the default) or per sample (for comparison).

All frames of one trial share a volume, a container placement and the camera's nuisances
(lighting, pose jitter), and consecutive frames are near-duplicates. Splitting per sample puts
frames of the same trial on both sides, so a model can score well by recognising the trial
rather than by estimating volume: the error it reports is optimistic for a new grasp. Grouped
folds keep every trial whole on one side, which is what a new trial looks like in deployment.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Literal

import numpy as np

from schemas.errors import ConfigError, DatasetError

Split = Literal["grouped", "random"]
SPLITS: Final[tuple[Split, ...]] = ("grouped", "random")


@dataclass(frozen=True, slots=True)
class Fold:
    index: int
    train: np.ndarray
    """Row indices used for training (and for the tactile statistics)."""
    test: np.ndarray
    """Row indices held out."""


def grouped_folds(trial_ids: np.ndarray, volume_ml: np.ndarray, *, k: int, seed: int) -> list[Fold]:
    """K folds with whole trials, stratified by each trial's mean volume.

    Trials are sorted by mean volume and dealt out in blocks of ``k``, each block shuffled with
    the seed, so every fold spans the volume range. Raises DatasetError when there are fewer
    trials than folds.
    """
    if k < 2:
        raise ConfigError(f"--folds {k}: need at least 2 folds")
    ids = np.asarray(trial_ids)
    trials, inverse = np.unique(ids, return_inverse=True)
    if len(trials) < k:
        raise DatasetError(
            f"{len(trials)} trials cannot make {k} grouped folds; use --folds {max(2, len(trials))} or more trials"
        )
    sums = np.bincount(inverse, weights=np.asarray(volume_ml, dtype=np.float64))
    means = sums / np.bincount(inverse)
    order = np.lexsort((trials, means))
    rng = np.random.default_rng(seed)
    fold_of_trial = np.empty(len(trials), dtype=np.int64)
    for start in range(0, len(order), k):
        block = order[start : start + k]
        fold_of_trial[block] = rng.permutation(k)[: len(block)]
    fold_of_row = fold_of_trial[inverse]
    rows = np.arange(len(ids))
    return [
        Fold(index=f, train=rows[fold_of_row != f], test=rows[fold_of_row == f]) for f in range(k)
    ]


def random_folds(n_rows: int, *, k: int, seed: int) -> list[Fold]:
    """K folds of shuffled individual rows (frames of one trial land on both sides)."""
    if k < 2:
        raise ConfigError(f"--folds {k}: need at least 2 folds")
    if n_rows < k:
        raise DatasetError(f"{n_rows} pairs cannot make {k} folds")
    perm = np.random.default_rng(seed).permutation(n_rows)
    parts = np.array_split(perm, k)
    return [
        Fold(
            index=f,
            train=np.sort(np.concatenate(parts[:f] + parts[f + 1 :])),
            test=np.sort(parts[f]),
        )
        for f in range(k)
    ]


def make_folds(
    split: Split, trial_ids: np.ndarray, volume_ml: np.ndarray, *, k: int, seed: int
) -> list[Fold]:
    if split == "grouped":
        return grouped_folds(trial_ids, volume_ml, k=k, seed=seed)
    if split == "random":
        return random_folds(len(trial_ids), k=k, seed=seed)
    raise ConfigError(f"--split {split!r}: choose one of {', '.join(SPLITS)}")


def add_to_training(folds: list[Fold], rows: np.ndarray) -> list[Fold]:
    """``folds`` with ``rows`` added to every training side; they are never held out."""
    extra = np.asarray(rows, dtype=np.int64)
    return [Fold(f.index, np.concatenate([f.train, extra]), f.test) for f in folds]
