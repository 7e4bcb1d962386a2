"""Evaluation metrics: mean absolute volume error per fold, mean +/- standard error over folds."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np


@dataclass(slots=True)
class FoldMetrics:
    """One held-out fold's result."""

    fold: int
    mae_ml: float
    """Mean absolute error of the predicted volume, millilitres, over the evaluated frames."""
    rmse_ml: float
    accuracy: float | None
    """Fraction of frames whose predicted 10 ml class is right (models with a class head)."""
    n_test: int
    """Frames evaluated."""
    n_test_trials: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def mean_se(values: list[float]) -> tuple[float, float]:
    """Mean and standard error (sample std / sqrt(n)); the error is NaN for a single value."""
    arr = np.asarray(values, dtype=np.float64)
    if len(arr) == 0:
        raise ValueError("no values")
    se = float(arr.std(ddof=1) / math.sqrt(len(arr))) if len(arr) > 1 else math.nan
    return float(arr.mean()), se


class ErrorSums:
    """Running sums for MAE, RMSE and accuracy, mergeable across processes as a flat list."""

    def __init__(self) -> None:
        self.abs_err = 0.0
        self.sq_err = 0.0
        self.correct = 0.0
        self.n = 0.0

    def add(self, pred_ml: np.ndarray, true_ml: np.ndarray, correct: int = 0) -> None:
        err = np.asarray(pred_ml, dtype=np.float64) - np.asarray(true_ml, dtype=np.float64)
        self.abs_err += float(np.abs(err).sum())
        self.sq_err += float((err**2).sum())
        self.correct += correct
        self.n += len(err)

    def as_list(self) -> list[float]:
        return [self.abs_err, self.sq_err, self.correct, self.n]

    @classmethod
    def from_list(cls, values: list[float]) -> ErrorSums:
        out = cls()
        out.abs_err, out.sq_err, out.correct, out.n = values
        return out

    @property
    def mae(self) -> float:
        return self.abs_err / self.n if self.n else math.nan

    @property
    def rmse(self) -> float:
        return math.sqrt(self.sq_err / self.n) if self.n else math.nan

    @property
    def accuracy(self) -> float:
        return self.correct / self.n if self.n else math.nan


# -- split-conformal intervals -----------------------------------------------------------------

#: The coverage level of the intervals ``vt-train`` reports and writes into checkpoints.
INTERVAL_LEVEL = 0.9


def conformal_quantile(abs_errors: np.ndarray, level: float = INTERVAL_LEVEL) -> float:
    """Split-conformal half-width: the ``ceil((n + 1) * level)``-th smallest of ``n`` absolute
    errors (the ``ceil((n + 1) * level) / n`` empirical quantile), ``inf`` when that rank
    exceeds ``n`` (too few errors for the level).

    With exchangeable calibration and test errors, ``|error| <= q`` holds for a new one with
    probability at least ``level``.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level {level} outside (0, 1)")
    err = np.sort(np.abs(np.asarray(abs_errors, dtype=np.float64)).ravel())
    if len(err) == 0:
        raise ValueError("no errors")
    rank = math.ceil((len(err) + 1) * level)
    return float(err[rank - 1]) if rank <= len(err) else math.inf


@dataclass(slots=True)
class IntervalCheck:
    """The conformal half-width of one variant and its leave-one-fold-out coverage."""

    level: float
    half_width_ml: float
    """From the held-out errors of all folds together (what the all-data model carries)."""
    n_frames: int
    n_trials: int
    half_width_per_fold_ml: list[float]
    """Entry k: the half-width from every fold but k."""
    coverage_per_fold: list[float]
    """Entry k: fraction of fold k's frames with ``|error| <= half_width_per_fold_ml[k]``
    (fold k's errors were not used for that half-width)."""
    trial_coverage_per_fold: list[float]
    """Entry k: fold k's trials' mean per-trial coverage (each trial weighs the same)."""

    @property
    def coverage_mean(self) -> float:
        return float(np.mean(self.coverage_per_fold)) if self.coverage_per_fold else math.nan

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["coverage_mean"] = self.coverage_mean
        return out


def interval_check(
    abs_errors_by_fold: list[np.ndarray],
    trial_ids_by_fold: list[np.ndarray] | None = None,
    *,
    level: float = INTERVAL_LEVEL,
) -> IntervalCheck:
    """Half-width over all folds' frames, and each fold's coverage by the other folds' one.

    Frames of a trial are correlated (one grasp, one volume), so a frame-level quantile
    calibrated and checked on frames of the same trials would look better than it is for a
    new grasp; with folds grouped by trial, the leave-one-fold-out check measures coverage
    on trials none of whose frames calibrated the half-width.
    """
    errs = [np.abs(np.asarray(e, dtype=np.float64)).ravel() for e in abs_errors_by_fold]
    if not errs or not any(len(e) for e in errs):
        raise ValueError("no errors")
    ids = trial_ids_by_fold or [np.zeros(len(e), dtype=object) for e in errs]
    if len(ids) != len(errs) or any(len(i) != len(e) for i, e in zip(ids, errs, strict=True)):
        raise ValueError("trial ids do not match the errors")
    widths, cover, trial_cover = [], [], []
    for k, held in enumerate(errs):
        rest = [e for j, e in enumerate(errs) if j != k]
        calib = np.concatenate(rest) if rest else np.zeros(0)
        if len(calib) == 0 or len(held) == 0:
            continue
        q = conformal_quantile(calib, level)
        inside = held <= q
        widths.append(q)
        cover.append(float(inside.mean()))
        per_trial = [float(inside[ids[k] == t].mean()) for t in np.unique(ids[k])]
        trial_cover.append(float(np.mean(per_trial)))
    every = np.concatenate(errs)
    n_trials = len(np.unique(np.concatenate(ids))) if trial_ids_by_fold is not None else 0
    return IntervalCheck(
        level=level,
        half_width_ml=conformal_quantile(every, level),
        n_frames=len(every),
        n_trials=n_trials,
        half_width_per_fold_ml=widths,
        coverage_per_fold=cover,
        trial_coverage_per_fold=trial_cover,
    )
