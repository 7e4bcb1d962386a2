"""Reference estimators: closed-form ridge regressions on the tactile input.

A learned model earns its place in Table 1 only if it beats what a linear (or quadratic) law on
the same 27 skin values already gets. ``vt-train`` therefore cross-validates two references on
every run, in numpy and in closed form (seconds for a whole run):

- ``ridge``: ridge regression on the standardised features;
- ``poly2-ridge``: ridge on the standardised features, all their pairwise products and their
  squares (the products of the standardised features, each column standardised again);

and, when the run trains a model that sees the camera, ``image-ridge``: ridge on the stored image
shrunk to 8 x 8 RGB (192 values; decoded at 1/8 scale in the JPEG's DCT domain, about a second
for 5000 images).

The tactile features are the run's tactile input (:func:`training.data.tactile_inputs`: ``raw`` or
``tared``) plus the grip force when the dataset has it. Each reference is fitted on exactly
the training rows of each fold and scored on the held-out rows the learned models are scored
on (the same frames of each held-out trial), with predictions clipped to ``[0, max_volume]``
as the learned models' are. The ridge penalty is chosen by an inner split, grouped by trial,
of the training rows only (:func:`choose_alpha`): no held-out frame, feature or volume enters
the choice, nor the standardisation.
"""

from __future__ import annotations

import ctypes
import functools
import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Final, TypeVar

import cv2
import numpy as np

from schemas.errors import DatasetError
from schemas.tactile import N_CHANNELS
from training.data import LoadedDataset, stored_image, tactile_inputs
from training.folds import Fold, grouped_folds
from training.metrics import FoldMetrics

REFERENCES: Final = ("ridge", "poly2-ridge")
IMAGE_REFERENCE: Final = "image-ridge"
#: Side of the image reference's thumbnail, pixels.
IMAGE_GRID: Final = 8
#: Ridge penalties searched (the design's columns are standardised, so these are on the scale of
#: the number of training rows: 1e-6 is least squares, 1e5 almost the mean).
ALPHAS: Final = tuple(float(a) for a in np.logspace(-6, 5, 23))
INNER_FOLDS: Final = 3
#: The standard deviation below which a feature counts as constant (it is then only centred).
_MIN_STD: Final = 1e-9


@dataclass(frozen=True, slots=True)
class _BlasThreads:
    get: Any
    set: Any


@functools.cache
def _numpy_openblas() -> _BlasThreads | None:
    """The thread controls of the OpenBLAS numpy bundles (``numpy.libs``), if loaded."""
    try:
        with open("/proc/self/maps", encoding="utf-8") as maps:
            paths = sorted(
                {p for p in (line.split()[-1] for line in maps) if "openblas" in p and "numpy" in p}
            )
    except OSError:
        return None
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for prefix in ("scipy_openblas", "openblas"):
            for suffix in ("64_", ""):
                get = getattr(lib, f"{prefix}_get_num_threads{suffix}", None)
                set_ = getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
                if get is not None and set_ is not None:
                    get.restype = ctypes.c_int
                    set_.argtypes = [ctypes.c_int]
                    set_.restype = None
                    return _BlasThreads(get, set_)
    return None


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """numpy's BLAS on one thread inside the block (restored after; a no-op where numpy's BLAS
    is not its bundled OpenBLAS). The references' matrices (a few hundred columns) gain little
    from a second thread, and on cores that other processes keep busy two BLAS threads wait on
    each other: measured on 2 shared cores, ``poly2-ridge`` for 3 folds over 4950 pairs took
    1.1 s on one thread against 12-15 s on two."""
    blas = _numpy_openblas()
    if blas is None:
        yield
        return
    before = int(blas.get())
    blas.set(1)
    try:
        yield
    finally:
        blas.set(max(before, 1))


_F = TypeVar("_F", bound=Callable[..., Any])


def _on_one_blas_thread(fn: _F) -> _F:
    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with one_blas_thread():
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


def _expand(kind: str, z: np.ndarray) -> np.ndarray:
    if kind == "ridge":
        return z
    if kind == "poly2-ridge":
        i, j = np.triu_indices(z.shape[1])
        return np.concatenate([z, z[:, i] * z[:, j]], axis=1)
    raise ValueError(f"reference {kind!r}: expected one of {', '.join(REFERENCES)}")


_CHUNK_ROWS: Final = 4096
"""Rows expanded at a time: a poly2 design is 434 float64 columns (3.5 KB) a row, so the
whole matrix would grow with the dataset; its sums and Gram matrix are taken in chunks."""


def _chunks(n: int) -> list[slice]:
    return [slice(a, min(a + _CHUNK_ROWS, n)) for a in range(0, n, _CHUNK_ROWS)]


def _scale(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = x.mean(axis=0)
    std = x.std(axis=0)
    return mean, np.where(std > _MIN_STD, std, 1.0)


@dataclass(frozen=True, slots=True)
class Design:
    """The feature map of a reference, fitted on training rows only."""

    kind: str
    mean: np.ndarray
    std: np.ndarray
    col_mean: np.ndarray
    col_std: np.ndarray

    @classmethod
    def fit(cls, kind: str, x: np.ndarray) -> Design:
        x = np.asarray(x, dtype=np.float64)
        mean, std = _scale(x)
        parts = _chunks(len(x))
        # the expanded columns' mean and (population) std, two passes over chunks of rows
        total = sum(_expand(kind, (x[c] - mean) / std).sum(axis=0) for c in parts)
        col_mean = np.asarray(total) / len(x)
        sq = sum(((_expand(kind, (x[c] - mean) / std) - col_mean) ** 2).sum(axis=0) for c in parts)
        col_std = np.sqrt(np.asarray(sq) / len(x))
        return cls(kind, mean, std, col_mean, np.where(col_std > _MIN_STD, col_std, 1.0))

    def transform(self, x: np.ndarray) -> np.ndarray:
        z = (np.asarray(x, dtype=np.float64) - self.mean) / self.std
        return (_expand(self.kind, z) - self.col_mean) / self.col_std

    def apply(self, x: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """``transform(x) @ weights``, a chunk of rows at a time."""
        x = np.asarray(x, dtype=np.float64)
        out = np.empty((len(x), *weights.shape[1:]), dtype=np.float64)
        for c in _chunks(len(x)):
            out[c] = self.transform(x[c]) @ weights
        return out

    @property
    def n_columns(self) -> int:
        return len(self.col_mean)


@dataclass(frozen=True, slots=True)
class _Solution:
    """Ridge solutions for every penalty at once: ``w(alpha) = V diag(1 / (s + alpha)) V^T X^T y``
    from one eigendecomposition of the Gram matrix ``X^T X = V diag(s) V^T``."""

    vecs: np.ndarray
    eigs: np.ndarray
    proj: np.ndarray
    """``V^T X^T (y - mean y)``."""
    y_mean: float

    @classmethod
    def of(cls, design: Design, x: np.ndarray, y: np.ndarray) -> _Solution:
        """Of the rows ``x`` through ``design``: the Gram matrix summed a chunk at a time."""
        y = np.asarray(y, dtype=np.float64)
        y_mean = float(y.mean())
        gram = np.zeros((design.n_columns, design.n_columns))
        xty = np.zeros(design.n_columns)
        for c in _chunks(len(x)):
            d = design.transform(x[c])
            gram += d.T @ d
            xty += d.T @ (y[c] - y_mean)
        eigs, vecs = np.linalg.eigh(gram)
        return cls(vecs, np.maximum(eigs, 0.0), vecs.T @ xty, y_mean)

    def weights(self, alphas: np.ndarray) -> np.ndarray:
        """``(columns, len(alphas))``."""
        return self.vecs @ (self.proj[:, None] / (self.eigs[:, None] + alphas[None, :]))


def _clip(pred: np.ndarray, max_volume_ml: float | None) -> np.ndarray:
    return pred if max_volume_ml is None else np.clip(pred, 0.0, max_volume_ml)


@dataclass(frozen=True, slots=True)
class RidgeModel:
    """A fitted reference: ``predict(x)`` in millilitres, clipped like the learned models."""

    design: Design
    weights: np.ndarray
    intercept: float
    alpha: float
    max_volume_ml: float | None = None

    def predict(self, x: np.ndarray) -> np.ndarray:
        pred = self.design.apply(x, self.weights) + self.intercept
        return _clip(pred, self.max_volume_ml)


@dataclass(frozen=True, slots=True)
class PenaltySearch:
    """How a reference's ridge penalty is chosen: among ``alphas``, by an inner
    ``inner_folds``-fold split grouped by trial (shuffled with ``seed``), scoring predictions
    clipped to [0, ``max_volume_ml``] (None: not clipped) as the fitted model's are."""

    alphas: tuple[float, ...] = ALPHAS
    inner_folds: int = INNER_FOLDS
    seed: int = 0
    max_volume_ml: float | None = None


_DEFAULT_SEARCH: Final = PenaltySearch()


def _solve(kind: str, x: np.ndarray, y: np.ndarray) -> tuple[Design, _Solution]:
    """The design of ``kind`` fitted on the rows ``x`` and the ridge solutions of ``y`` on it."""
    design = Design.fit(kind, x)
    return design, _Solution.of(design, x, y)


@_on_one_blas_thread
def choose_alpha(
    kind: str,
    x: np.ndarray,
    y: np.ndarray,
    groups: np.ndarray,
    search: PenaltySearch = _DEFAULT_SEARCH,
) -> tuple[float, list[float]]:
    """The penalty with the lowest mean absolute error over an inner K-fold split of the rows
    given (grouped by ``groups``, the trial ids; design refitted on each inner training part),
    and that error for every penalty. With fewer than 2 groups, the middle penalty.
    """
    grid = np.asarray(search.alphas, dtype=np.float64)
    n_groups = len(np.unique(groups))
    if n_groups < 2:
        return float(grid[len(grid) // 2]), [math.nan] * len(grid)
    abs_err = np.zeros(len(grid))
    n = 0
    k = min(search.inner_folds, n_groups)
    for fold in grouped_folds(groups, y, k=k, seed=search.seed):
        design, sol = _solve(kind, x[fold.train], y[fold.train])
        pred = design.apply(x[fold.test], sol.weights(grid)) + sol.y_mean
        abs_err += np.abs(_clip(pred, search.max_volume_ml) - y[fold.test][:, None]).sum(axis=0)
        n += len(fold.test)
    mae = abs_err / n
    return float(grid[int(np.argmin(mae))]), [float(v) for v in mae]


@_on_one_blas_thread
def fit_reference(
    kind: str,
    x: np.ndarray,
    y: np.ndarray,
    groups: np.ndarray,
    search: PenaltySearch = _DEFAULT_SEARCH,
) -> tuple[RidgeModel, list[float]]:
    """Choose the penalty on ``(x, y)`` (:func:`choose_alpha`), then fit on all of it; returns
    the model and the inner mean absolute error per penalty."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim != 2 or len(x) != len(y) or len(x) == 0:
        raise ValueError(f"expected (n > 0, d) features and n volumes, got {x.shape}, {y.shape}")
    alpha, inner = choose_alpha(kind, x, y, np.asarray(groups), search)
    design, sol = _solve(kind, x, y)
    weights = sol.weights(np.asarray([alpha]))[:, 0]
    return RidgeModel(design, weights, sol.y_mean, alpha, search.max_volume_ml), inner


@dataclass(slots=True)
class ReferenceResult:
    """One reference cross-validated: per-fold metrics and held-out predictions."""

    name: str
    tactile_input: str
    features: list[str]
    folds: list[FoldMetrics] = field(default_factory=list)
    alphas: list[float] = field(default_factory=list)
    """The penalty chosen in each fold (on that fold's training rows)."""
    test_rows: list[np.ndarray] = field(default_factory=list)
    trial_ids: list[np.ndarray] = field(default_factory=list)
    predictions_ml: list[np.ndarray] = field(default_factory=list)
    truths_ml: list[np.ndarray] = field(default_factory=list)
    models: list[RidgeModel] = field(default_factory=list)
    seconds: float = 0.0


@_on_one_blas_thread
def cross_validate(
    kind: str,
    x: np.ndarray,
    y: np.ndarray,
    trial_ids: np.ndarray,
    folds: list[Fold],
    test_rows: list[np.ndarray],
    *,
    seed: int = 0,
    max_volume_ml: float | None = None,
    alphas: tuple[float, ...] = ALPHAS,
    tactile_mode: str = "raw",
    features: list[str] | None = None,
    name: str | None = None,
) -> ReferenceResult:
    """Fit ``kind`` on each fold's training rows, score it on ``test_rows[k]`` (the rows the
    learned models are scored on, a subset of ``folds[k].test``); ``name`` (default ``kind``)
    names the result."""
    if len(folds) != len(test_rows):
        raise ValueError(f"{len(folds)} folds but {len(test_rows)} sets of test rows")
    t0 = time.perf_counter()
    y = np.asarray(y, dtype=np.float64)
    ids = np.asarray(trial_ids)
    out = ReferenceResult(name or kind, tactile_mode, list(features or []))
    for fold, rows in zip(folds, test_rows, strict=True):
        tr = fold.train
        search = PenaltySearch(
            alphas, seed=seed + 7919 * (fold.index + 1), max_volume_ml=max_volume_ml
        )
        model, _ = fit_reference(kind, x[tr], y[tr], ids[tr], search)
        pred = model.predict(x[rows])
        truth = y[rows]
        err = pred - truth
        out.folds.append(
            FoldMetrics(
                fold=fold.index,
                mae_ml=float(np.abs(err).mean()) if len(err) else math.nan,
                rmse_ml=float(np.sqrt((err**2).mean())) if len(err) else math.nan,
                accuracy=None,
                n_test=len(rows),
                n_test_trials=len(set(ids[rows].tolist())),
            )
        )
        out.alphas.append(model.alpha)
        out.test_rows.append(np.asarray(rows))
        out.trial_ids.append(ids[rows])
        out.predictions_ml.append(pred)
        out.truths_ml.append(truth)
        out.models.append(model)
    out.seconds = time.perf_counter() - t0
    return out


# -- features from a dataset -------------------------------------------------------------------


def _tactile(data: LoadedDataset, mode: str) -> np.ndarray:
    """The run's tactile input for every row (before z-scoring), float64 ``(N, 27)``, as the
    learned models get it (:func:`training.data.tactile_inputs`)."""
    try:
        values = tactile_inputs(data.pairs, None, mode)
    except DatasetError as exc:
        raise DatasetError(f"{data.root}: {exc}") from None
    return np.asarray(values, dtype=np.float64)


def grip_force(data: LoadedDataset) -> np.ndarray | None:
    """Each row's grip force (N), the dataset's ``grip_force_n`` column, as float64; None when
    the dataset has none or it is not finite."""
    force = data.pairs.grip_force_n
    if force is None:
        return None
    force = np.asarray(force, dtype=np.float64)
    return force if force.shape == (len(data.pairs),) and np.isfinite(force).all() else None


def reference_features(data: LoadedDataset, mode: str) -> tuple[np.ndarray, list[str]]:
    """``(N, 27 [+ 1])`` features of every row and their names: the tactile input of ``mode``
    (the 27 channels in schemas.tactile order, ``manifest.tactile_channels``' names), then the
    grip force when the dataset has it."""
    x = _tactile(data, mode)
    names = list(data.manifest.tactile_channels or []) or [f"c{i}" for i in range(N_CHANNELS)]
    names = [f"{n}_{mode}" for n in names]
    force = grip_force(data)
    if force is not None:
        x = np.concatenate([x, force[:, None]], axis=1)
        names.append("grip_force_n")
    return x, names


def run_references(
    data: LoadedDataset,
    folds: list[Fold],
    test_rows: list[np.ndarray],
    *,
    mode: str,
    seed: int = 0,
    kinds: tuple[str, ...] = REFERENCES,
) -> dict[str, ReferenceResult]:
    """Every reference of ``kinds`` on ``data``'s ``mode`` tactile input, cross-validated on
    ``folds`` and scored on ``test_rows``."""
    x, names = reference_features(data, mode)
    return {
        kind: _cross_validate_on(data, kind, x, names, folds, test_rows, seed=seed, mode=mode)
        for kind in kinds
    }


def _cross_validate_on(
    data: LoadedDataset,
    kind: str,
    x: np.ndarray,
    names: list[str],
    folds: list[Fold],
    test_rows: list[np.ndarray],
    *,
    seed: int,
    mode: str,
    name: str | None = None,
) -> ReferenceResult:
    """:func:`cross_validate` of ``kind`` on the features ``x`` (named ``names``) of ``data``'s
    rows, against their volumes, grouped by trial, clipped to the manifest's maximum volume;
    ``mode`` is the input the result names (a tactile mode, or ``image``)."""
    return cross_validate(
        kind,
        x,
        data.pairs.volume_ml,
        data.pairs.trial_id,
        folds,
        test_rows,
        seed=seed,
        max_volume_ml=float(data.manifest.max_volume_ml),
        tactile_mode=mode,
        features=names,
        name=name,
    )


def image_features(data: LoadedDataset, side: int = IMAGE_GRID) -> np.ndarray:
    """Every stored image shrunk to ``side`` x ``side`` RGB, float64 ``(N, 3 * side**2)``
    (0-255): decoded at 1/8 scale, then area-averaged."""
    out = np.empty((len(data.pairs), 3 * side * side), dtype=np.float64)
    for i, jpeg in enumerate(data.pairs.image_jpeg):
        stored = stored_image(data.pairs, i) if jpeg is None else jpeg
        small = cv2.imdecode(np.frombuffer(stored, dtype=np.uint8), cv2.IMREAD_REDUCED_COLOR_8)
        if small is None:
            raise DatasetError(
                f"{data.root}: trial {data.pairs.trial_id[i]} pair {data.pairs.pair_index[i]}: "
                "the image does not decode"
            )
        thumb = cv2.resize(small, (side, side), interpolation=cv2.INTER_AREA)
        out[i] = cv2.cvtColor(thumb, cv2.COLOR_BGR2RGB).reshape(-1)
    return out


def run_image_reference(
    data: LoadedDataset, folds: list[Fold], test_rows: list[np.ndarray], *, seed: int = 0
) -> ReferenceResult:
    """``image-ridge``: ridge on :func:`image_features`, cross-validated like the others."""
    x = image_features(data)
    side = IMAGE_GRID
    names = [f"px{r}_{c}_{ch}" for r in range(side) for c in range(side) for ch in "rgb"]
    return _cross_validate_on(
        data, "ridge", x, names, folds, test_rows, seed=seed, mode="image", name=IMAGE_REFERENCE
    )
