"""Feeding a loaded dataset to the model: which rows an epoch draws, and the batches.

:class:`PairSet` yields uint8 image crops and the model's tactile input before z-scoring
(:func:`training.data.tactile_inputs`); normalisation happens in the training step on the
compute device, since moving float32 batches between loader processes costs more than the
decoding itself (measured on the 2-core machine).

Consecutive frames of a static trial are near-duplicates (same volume, same scene), so an epoch
may draw only ``frames_per_trial`` frames from each trial (:func:`epoch_rows`); evaluation may
use evenly spaced frames (:func:`spaced_rows`).
"""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader
from torch.utils.data import Dataset as TorchDataset

from schemas.errors import DatasetError
from training.data import Pairs, stored_image, tactile_inputs
from training.preprocess import jitter_image, prepare_image, random_crop_image


def epoch_rows(
    groups: Iterable[np.ndarray], *, frames_per_trial: int | None, rng: np.random.Generator
) -> np.ndarray:
    """One epoch's rows, shuffled: all rows, or up to ``frames_per_trial`` drawn per trial."""
    chosen = []
    for rows in groups:
        if frames_per_trial is None or len(rows) <= frames_per_trial:
            chosen.append(rows)
        else:
            chosen.append(rng.choice(rows, size=frames_per_trial, replace=False))
    out = np.concatenate(chosen) if chosen else np.zeros(0, dtype=np.int64)
    return rng.permutation(out)


def spaced_rows(groups: Iterable[np.ndarray], *, frames_per_trial: int | None) -> np.ndarray:
    """Evaluation rows: all, or ``frames_per_trial`` evenly spaced frames of each trial."""
    chosen = []
    for rows in groups:
        if frames_per_trial is None or len(rows) <= frames_per_trial:
            chosen.append(rows)
        else:
            idx = np.linspace(0, len(rows) - 1, frames_per_trial).round().astype(np.int64)
            chosen.append(rows[idx])
    return np.concatenate(chosen) if chosen else np.zeros(0, dtype=np.int64)


class PairSet(TorchDataset[tuple[Tensor, Tensor, Tensor, Tensor]]):
    """``(image uint8 (3, S, S) or (3, height, width) of a window, or empty, tactile (27,), volume_ml, label)`` per row.

    ``tactile`` is the model's tactile input of ``tactile_input`` before z-scoring
    (:func:`tactile_inputs`; ``raw``: the values as logged). With ``offsets`` (one
    ``(top, left)`` per row) images are random crops for training; without, the evaluation
    crop of :func:`training.preprocess.prepare_image`. With ``with_images=False``
    (tactile-only models) nothing is decoded. :attr:`baseline_ut` holds each item's baseline,
    for an evaluation that feeds raw values and baselines to the serving path.
    """

    def __init__(
        self,
        pairs: Pairs,
        rows: np.ndarray,
        *,
        input_size: int,
        stored_size: tuple[int, int],
        with_images: bool,
        offsets: np.ndarray | None = None,
        pad: int = 0,
        image_fit: str = "squash",
        tactile_input: str = "raw",
        grip: bool = False,
        gains: np.ndarray | None = None,
        window_px: tuple[int, ...] | list[int] | None = None,
        shift: int = 0,
    ) -> None:
        self.pairs = pairs
        self.rows = np.asarray(rows, dtype=np.int64)
        self.tactile = tactile_inputs(pairs, self.rows, tactile_input, grip=grip)
        self.baseline_ut = pairs.tactile_baseline_ut[self.rows]
        """(len(rows), 27) float32: the baseline of each item's trial (NaN: none)."""
        self.input_size = input_size
        self.stored_size = stored_size
        self.with_images = with_images
        self.offsets = offsets
        self.pad = pad
        self.gains = gains
        """``(len(rows), 3)`` per-channel photometric gains of training crops, or None."""
        self.image_fit = image_fit
        self.window_px = window_px
        """The model's image window (:func:`training.preprocess.prepare_image`), or None."""
        self.shift = shift
        if offsets is not None and offsets.shape != (len(self.rows), 2):
            raise ValueError(f"offsets {offsets.shape} do not match {len(self.rows)} rows")

    def __len__(self) -> int:
        return len(self.rows)

    def _image(self, i: int, row: int) -> Tensor:
        jpeg = stored_image(self.pairs, row)
        try:
            if self.offsets is None:
                return prepare_image(
                    jpeg,
                    input_size=self.input_size,
                    stored_size=self.stored_size,
                    image_fit=self.image_fit,
                    window_px=self.window_px,
                )
            top, left = (int(v) for v in self.offsets[i])
            crop = random_crop_image(
                jpeg,
                input_size=self.input_size,
                stored_size=self.stored_size,
                image_fit=self.image_fit,
                top=top,
                left=left,
                pad=self.pad,
                window_px=self.window_px,
                shift=self.shift,
            )
            return crop if self.gains is None else jitter_image(crop, self.gains[i])
        except ValueError as exc:
            raise DatasetError(
                f"trial {self.pairs.trial_id[row]} pair {self.pairs.pair_index[row]}: {exc}"
            ) from None

    def __getitem__(self, i: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        row = int(self.rows[i])
        image = self._image(i, row) if self.with_images else torch.zeros(0, dtype=torch.uint8)
        return (
            image,
            torch.from_numpy(self.tactile[i]),
            torch.tensor(self.pairs.volume_ml[row], dtype=torch.float32),
            torch.tensor(self.pairs.label[row], dtype=torch.int64),
        )


def _worker_init(_: int) -> None:
    cv2.setNumThreads(1)  # one decoding thread per worker; the cores belong to the model


def make_loader(
    dataset: PairSet, *, batch_size: int, num_workers: int
) -> DataLoader[tuple[Tensor, Tensor, Tensor, Tensor]]:
    """Batches in the dataset's row order (the epoch plan is already shuffled and seeded)."""
    workers = num_workers if dataset.with_images else 0
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=False,
        num_workers=workers,
        persistent_workers=False,
        prefetch_factor=4 if workers else None,
        worker_init_fn=_worker_init if workers else None,
    )
