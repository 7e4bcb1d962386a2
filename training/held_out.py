"""Each cross-validation fold's held-out frames, what a model predicted for them, and the
metrics and split-conformal interval made of them."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from training.data import LoadedDataset
from training.folds import Fold
from training.loader import spaced_rows
from training.metrics import INTERVAL_LEVEL, FoldMetrics, IntervalCheck, interval_check

PREDICTIONS = "predictions.npz"


@dataclass(slots=True)
class HeldOut:
    """One fold's held-out frames and what the model predicted for them."""

    rows: np.ndarray
    """Dataset rows (int64), in evaluation order."""
    trial_id: np.ndarray
    pred_ml: np.ndarray
    true_ml: np.ndarray
    heads_ml: dict[str, np.ndarray] | None = None
    """A late-fused model's two heads' own volumes (ml, ``"touch"`` and ``"image"``), from which
    :func:`fuse_late` makes ``pred_ml``; None for other models."""
    fusion_weight: float | None = None
    """The image head's weight ``pred_ml`` was made with (late fusion), chosen on other folds."""

    @property
    def abs_error_ml(self) -> np.ndarray:
        return np.abs(self.pred_ml - self.true_ml)

    def save(self, path: Path) -> None:
        """``foldK/predictions.npz`` (written atomically; plain arrays, no pickles)."""
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        arrays: dict[str, np.ndarray] = {
            "rows": self.rows.astype(np.int64),
            "trial_id": self.trial_id.astype(str),
            "pred_ml": self.pred_ml.astype(np.float64),
            "true_ml": self.true_ml.astype(np.float64),
        }
        for key, values in (self.heads_ml or {}).items():
            arrays[f"head_{key}_ml"] = values.astype(np.float64)
        if self.fusion_weight is not None:
            arrays["fusion_weight"] = np.asarray(self.fusion_weight, dtype=np.float64)
        with tmp.open("wb") as f:
            np.savez(f, **arrays)  # type: ignore[arg-type]
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path) -> HeldOut | None:
        """None when the file is missing (a fold finished by an older version) or unreadable."""
        try:
            with np.load(path, allow_pickle=False) as z:
                out = cls(z["rows"], z["trial_id"].astype(object), z["pred_ml"], z["true_ml"])
                heads = {k[5:-3]: z[k] for k in z.files if k.startswith("head_")}
                out.heads_ml = heads or None
                if "fusion_weight" in z.files:
                    out.fusion_weight = float(z["fusion_weight"])
        except (OSError, ValueError, KeyError):
            return None
        n = len(out.rows)
        sizes = [len(out.trial_id), len(out.pred_ml), len(out.true_ml)]
        sizes += [len(v) for v in (out.heads_ml or {}).values()]
        return out if all(size == n for size in sizes) else None


@dataclass(slots=True)
class FoldResult:
    metrics: FoldMetrics
    history: list[dict[str, Any]]
    held_out: HeldOut | None = None


@dataclass(slots=True)
class VariantResult:
    folds: list[FoldResult] = field(default_factory=list)
    interval: IntervalCheck | None = None
    fusion_weight: float | None = None
    """A late-fused variant's image-head weight over all folds (the all-data model's)."""

    @property
    def metrics(self) -> list[FoldMetrics]:
        return [f.metrics for f in self.folds]


def read_fold_metrics(path: Path) -> tuple[FoldMetrics, list[dict[str, Any]]] | None:
    if not path.exists():
        return None
    raw = json.loads(path.read_text(encoding="utf-8"))
    return FoldMetrics(**raw["metrics"]), raw["history"]


def held_out_rows(data: LoadedDataset, fold: Fold, frames_per_trial: int | None) -> np.ndarray:
    """The held-out rows a fold is scored on, learned models and references alike: every
    frame of each held-out trial, or ``frames_per_trial`` evenly spaced ones."""
    return spaced_rows(data.rows_by_trial(fold.test), frames_per_trial=frames_per_trial)


def fold_record(held: HeldOut, has_cls: bool, correct: np.ndarray, fold: int) -> FoldMetrics:
    err = held.pred_ml - held.true_ml
    n = len(err)
    return FoldMetrics(
        fold=fold,
        mae_ml=float(np.abs(err).mean()) if n else float("nan"),
        rmse_ml=float(np.sqrt((err**2).mean())) if n else float("nan"),
        accuracy=float(correct.mean()) if has_cls and n else None,
        n_test=n,
        n_test_trials=len(set(held.trial_id.tolist())),
    )


def fuse_late(held: HeldOut, weight: float, *, max_volume_ml: float) -> HeldOut:
    """``held`` with ``pred_ml`` made of its two heads' volumes with the image head's
    ``weight``, clipped to ``[0, max_volume_ml]`` as the serving path clips
    (:func:`training.inference.volumes_from_outputs`)."""
    if held.heads_ml is None:
        raise ValueError("these held-out frames carry no per-head volumes")
    touch, image = held.heads_ml["touch"], held.heads_ml["image"]
    pred = np.clip(touch + weight * (image - touch), 0.0, max_volume_ml)
    return HeldOut(held.rows, held.trial_id, pred, held.true_ml, held.heads_ml, weight)


def fuse_fold(
    held: HeldOut, weight: float, metrics: FoldMetrics, *, max_volume_ml: float
) -> tuple[HeldOut, FoldMetrics]:
    """A fold's held-out frames late-fused at ``weight`` (:func:`fuse_late`) and its
    ``metrics`` with the errors of those volumes; the class hits stay the ones ``metrics``
    recorded (the weight-0 classes)."""
    fused = fuse_late(held, weight, max_volume_ml=max_volume_ml)
    scored = fold_record(fused, False, np.zeros(0, dtype=bool), metrics.fold)
    return fused, replace(metrics, mae_ml=scored.mae_ml, rmse_ml=scored.rmse_ml)


def late_fusion_weight(touch_error: Any, image_error: Any) -> float:
    """The weight ``w`` of the image estimate in ``touch + w * (image - touch)`` that minimises
    the mean absolute error (the tables' metric) over held-out frames whose two errors
    (estimate - truth, any unit) are given, in ``[0, 1]`` (0: the image adds nothing the touch
    estimate lacks; 1: the touch adds nothing). A frame's error at ``w`` is ``|t + w (v - t)|
    = |v - t| |w - w_i|`` with ``w_i = t / (t - v)``, so the mean is least at the median of the
    ``w_i`` weighted by ``|v - t|`` (clipped to ``[0, 1]``: the mean is convex in ``w``). A
    head's bias counts against it. 0 for no frames, or when the two never differ."""
    t = np.asarray(touch_error, dtype=np.float64).ravel()
    v = np.asarray(image_error, dtype=np.float64).ravel()
    if t.shape != v.shape:
        raise ValueError(f"touch errors {t.shape} and image errors {v.shape} differ")
    gap = np.abs(v - t)
    keep = gap > 0.0
    if not keep.any():
        return 0.0
    at = t[keep] / (t[keep] - v[keep])
    order = np.argsort(at, kind="stable")
    cum = np.cumsum(gap[keep][order])
    w = float(at[order][np.searchsorted(cum, cum[-1] / 2.0)])
    return min(1.0, max(0.0, w))


def late_weights(held: list[HeldOut]) -> tuple[list[float], float]:
    """The image head's weight for each fold, chosen on the *other* folds' held-out frames
    (cross-fitting: no fold's own truth picks its weight), and the weight over all folds (for
    the model trained on all data); :func:`late_fusion_weight` of the heads' errors."""

    def errors(parts: list[HeldOut]) -> tuple[np.ndarray, np.ndarray]:
        heads = [h.heads_ml for h in parts if h.heads_ml is not None]
        truth = [h.true_ml for h in parts if h.heads_ml is not None]
        if not heads:
            return np.zeros(0), np.zeros(0)
        return (
            np.concatenate([h["touch"] for h in heads]) - np.concatenate(truth),
            np.concatenate([h["image"] for h in heads]) - np.concatenate(truth),
        )

    per_fold = [
        late_fusion_weight(*errors([h for j, h in enumerate(held) if j != i]))
        for i in range(len(held))
    ]
    return per_fold, late_fusion_weight(*errors(held))


def variant_interval(result: VariantResult) -> IntervalCheck | None:
    """The split-conformal half-width over every fold's held-out frames and its
    leave-one-fold-out coverage; None when a fold's predictions are not recorded."""
    held = [f.held_out for f in result.folds]
    if not held or any(h is None or len(h.rows) == 0 for h in held):
        return None
    return interval_check(
        [h.abs_error_ml for h in held if h is not None],
        [h.trial_id for h in held if h is not None],
        level=INTERVAL_LEVEL,
    )
