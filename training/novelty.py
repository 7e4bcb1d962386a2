"""How unfamiliar an observation is to a model: a novelty score and its calibrated threshold.

A model is only right on input like the input it was trained on. A magnetic skin is hand-made:
another unit has other magnet moments, tilts and Hall-element misalignments, so the same grasp
reads differently, and a model trained on one unit estimates another's touch wrongly by tens of
millilitres while its interval still looks confident. The novelty score says so.

Method (``mahalanobis``): the tactile branch's input exactly as the model sees it (the 27 or 28
values of :func:`training.preprocess.prepare_tactile`, z-scored with the checkpoint's
statistics) is scored by its squared Mahalanobis distance to the training rows, divided by
the dimension (about 1 in distribution): ``d2(x) = (x - mu)^T P (x - mu) / d``, with ``mu`` the
rows' mean and ``P`` the inverse of their covariance shrunk towards its diagonal (Ledoit and
Wolf's target; the weight :data:`SHRINKAGE`). The frames of one skin lie close to a
low-dimensional surface (volume, grip force, where the pads sit), and the covariance's small
directions are exactly the ones another skin's response leaves.

The threshold is calibrated on held-out folds, as the interval is: for each cross-validation
fold the Gaussian is fitted on its training rows and its held-out trials are scored; the
threshold is the :data:`NOVELTY_LEVEL` quantile of the pooled held-out scores, so about 1 % of
the frames of trials the model has not seen but that come from its own rig are flagged. The
all-data model's Gaussian is fitted on every training row and stored with that threshold in
the checkpoint (:attr:`training.checkpoint.ModelInfo.novelty`).

The alternative measured beside it (``zmax``: the largest absolute z-score of the input's
values, a per-channel range check) is kept here for that comparison (docs/replay.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Final

import numpy as np

NOVELTY_LEVEL: Final = 0.99
"""The share of held-out frames of the training rig that the threshold lets through."""
SHRINKAGE: Final = 0.05
"""Weight of the covariance's diagonal in the shrunk estimate (keeps ``P`` finite when a
channel is nearly constant)."""
METHODS: Final = ("mahalanobis", "zmax")


@dataclass(frozen=True, slots=True)
class Gaussian:
    mean: np.ndarray
    precision: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray) -> Gaussian:
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or len(x) < 2:
            raise ValueError(f"novelty: need at least 2 rows of inputs, got shape {x.shape}")
        mean = x.mean(axis=0)
        cov = np.cov(x - mean, rowvar=False).reshape(x.shape[1], x.shape[1])
        diag = np.diag(np.maximum(np.diag(cov), 1e-6))
        shrunk = (1.0 - SHRINKAGE) * cov + SHRINKAGE * diag
        return cls(mean, np.linalg.pinv(shrunk, hermitian=True))

    def score(self, x: np.ndarray) -> np.ndarray:
        """Squared Mahalanobis distance over the dimension, per row."""
        d = np.atleast_2d(np.asarray(x, dtype=np.float64)) - self.mean
        return np.einsum("ij,jk,ik->i", d, self.precision, d) / d.shape[1]


def zmax(x: np.ndarray) -> np.ndarray:
    """The alternative score: the largest absolute value of a z-scored input row."""
    return np.max(np.abs(np.atleast_2d(x)), axis=1)


def score(method: str, x: np.ndarray, gaussian: Gaussian | None) -> np.ndarray:
    if method == "zmax":
        return zmax(x)
    assert gaussian is not None
    return gaussian.score(x)


def calibrate(
    x: np.ndarray,
    folds: Sequence[tuple[np.ndarray, np.ndarray]],
    *,
    method: str = "mahalanobis",
    level: float = NOVELTY_LEVEL,
) -> float:
    """The threshold: the ``level`` quantile of the held-out rows' scores, each fold's scored
    against a Gaussian of its own training rows (``folds``: ``(train rows, held-out rows)``)."""
    held: list[np.ndarray] = []
    for train, test in folds:
        if len(train) < 2 or len(test) == 0:
            continue
        gaussian = Gaussian.fit(x[train]) if method == "mahalanobis" else None
        held.append(score(method, x[test], gaussian))
    if not held:
        raise ValueError("novelty: no fold with training and held-out rows to calibrate on")
    return float(np.quantile(np.concatenate(held), level))


@dataclass(frozen=True, slots=True)
class Novelty:
    """What a checkpoint stores to score its inputs (``ModelInfo.novelty`` as a dict)."""

    method: str
    threshold: float
    level: float
    mean: list[float]
    precision: list[list[float]]
    input: str = "tactile"
    """What is scored: the tactile branch's normalised input."""

    @classmethod
    def build(
        cls,
        x: np.ndarray,
        folds: Sequence[tuple[np.ndarray, np.ndarray]],
        *,
        method: str = "mahalanobis",
        level: float = NOVELTY_LEVEL,
    ) -> Novelty:
        """Fitted on every row of ``x``, its threshold calibrated on ``folds``."""
        threshold = calibrate(x, folds, method=method, level=level)
        gaussian = Gaussian.fit(x)
        return cls(
            method=method,
            threshold=threshold,
            level=level,
            mean=[float(v) for v in gaussian.mean],
            precision=[[float(v) for v in row] for row in gaussian.precision],
        )

    @property
    def gaussian(self) -> Gaussian:
        return Gaussian(np.asarray(self.mean), np.asarray(self.precision))

    def scores(self, x: np.ndarray) -> np.ndarray:
        """The novelty of each row of the normalised input ``x``."""
        return score(self.method, x, self.gaussian if self.method == "mahalanobis" else None)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> Novelty:
        out = cls(**raw)
        if out.method not in METHODS:
            raise ValueError(f"novelty method {out.method!r}, this software knows {list(METHODS)}")
        d = len(out.mean)
        if len(out.precision) != d or any(len(r) != d for r in out.precision):
            raise ValueError(f"novelty precision is not {d} x {d}")
        if not (math.isfinite(out.threshold) and out.threshold > 0):
            raise ValueError(f"novelty threshold {out.threshold!r} is not a positive number")
        return out
