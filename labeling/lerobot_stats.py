"""Statistics of a LeRobot export, as LeRobot's ``compute_stats.py`` writes them to
``meta/stats.json`` and to each episode's ``stats/<feature>/<stat>`` columns: ``min``, ``max``,
``mean``, ``std`` (population), ``count`` and the quantiles ``q01`` ... ``q99``; images per
RGB channel in [0, 1], shape (3, 1, 1).

NaN values are left out of every statistic. A statistic with no finite value (a feature that
is NaN throughout, such as the baseline of a dataset without one) is NaN in the episodes'
Parquet columns, which hold it as a float; ``meta/stats.json`` leaves such a feature out
(:func:`finite_stats`) rather than writing ``null`` (which LeRobot reads as an object array
its normaliser refuses) or ``NaN`` (not JSON): LeRobot's normaliser passes a feature without
statistics through unchanged."""

from __future__ import annotations

import math
import warnings
from typing import Any, Final

import cv2
import numpy as np

from labeling.contract import decode_jpeg
from schemas.errors import ConfigError

QUANTILES: Final = (0.01, 0.10, 0.50, 0.90, 0.99)
STATS_IMAGE_PX: Final = 32
"""Images are shrunk (area averaging, which keeps the mean) to this side for their statistics."""


def feature_stats(values: np.ndarray) -> dict[str, list[Any]]:
    """Statistics over axis 0 of ``values`` ((n, d) numbers, or (n, 3, h, w) images in [0, 1],
    reduced per channel to shape (3, 1, 1)). NaN (a trial without a baseline, no grip force
    yet) is left out; a statistic with no finite value is NaN."""
    v = np.asarray(values, dtype=np.float64)
    axes: tuple[int, ...] = (0, 2, 3) if v.ndim == 4 else (0,)
    finite = np.isfinite(v)
    out: dict[str, Any] = {"count": [len(v)]}
    if not finite.any():
        nan = np.full(v.shape[1:2] if v.ndim == 4 else v.shape[1:], np.nan)
        for key in ("min", "max", "mean", "std", *_quantile_keys()):
            out[key] = nan
    else:
        with np.errstate(all="ignore"), warnings.catch_warnings():
            # all-NaN columns: those statistics become NaN on purpose
            warnings.simplefilter("ignore", RuntimeWarning)
            out["min"] = np.nanmin(v, axis=axes)
            out["max"] = np.nanmax(v, axis=axes)
            out["mean"] = np.nanmean(v, axis=axes)
            out["std"] = np.nanstd(v, axis=axes)
            flat = np.moveaxis(v, 1, -1).reshape(-1, v.shape[1]) if v.ndim == 4 else v
            for key, q in zip(_quantile_keys(), QUANTILES, strict=True):
                out[key] = np.nanquantile(flat, q, axis=0)
    for key, value in out.items():
        if key == "count":
            continue
        arr = np.asarray(value, dtype=np.float64)
        if v.ndim == 4:
            arr = arr.reshape(-1, 1, 1)
        out[key] = arr.tolist()
    return out


def finite_stats(stats: dict[str, list[Any]]) -> bool:
    """Every value of a feature's statistics is finite (it can go into ``meta/stats.json``)."""
    return all(
        math.isfinite(v) for values in stats.values() for v in np.ravel(np.asarray(values, float))
    )


def _quantile_keys() -> list[str]:
    return [f"q{round(q * 100):02d}" for q in QUANTILES]


def image_pixels(jpegs: list[bytes]) -> np.ndarray:
    """(n, 3, s, s) RGB in [0, 1] from JPEG bytes, shrunk to :data:`STATS_IMAGE_PX`."""
    out = np.empty((len(jpegs), 3, STATS_IMAGE_PX, STATS_IMAGE_PX), np.float32)
    for i, data in enumerate(jpegs):
        rgb = decode_jpeg(data, channels="RGB")
        if rgb is None:
            raise ConfigError(f"a stored image of frame {i} does not decode")
        small = cv2.resize(rgb, (STATS_IMAGE_PX, STATS_IMAGE_PX), interpolation=cv2.INTER_AREA)
        out[i] = small.transpose(2, 0, 1) / 255.0
    return out
