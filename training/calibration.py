"""The calibration images a checkpoint carries, and the ``int8`` runtime's use of them.

Static int8 quantisation (:mod:`training.runtimes`, ``int8``) fixes each layer's activation
range from a few inputs run through the network before it is converted. Those inputs have to
look like what the model will see, so they come from its own training data: when a model with
an image branch is saved at the end of training, :data:`N_CALIBRATION` of its training frames
are stored in the checkpoint as the network sees them (the evaluation preprocessing, uint8):
one frame from each of 32 trials spread over the training set, at spread points of their
trials. The runtime is then built from
the checkpoint alone, the same way on every machine: the same images give the same int8 model.
"""

from __future__ import annotations

from typing import Final

import numpy as np
import torch
from torch import Tensor

from training.checkpoint import ModelInfo
from training.data import LoadedDataset, stored_image
from training.inference import model_image

N_CALIBRATION: Final = 32
"""Images stored per checkpoint: 32 x 3 x 224 x 224 bytes = 4.8 MB at the paper's input size
(a ResNet-34 checkpoint is ~85 MB), 0.4 MB at the ``cpu`` preset's 64 px."""


def calibration_images(
    data: LoadedDataset, rows: np.ndarray, info: ModelInfo, *, n: int = N_CALIBRATION
) -> Tensor | None:
    """uint8 ``(<= n, 3, S, S)``: the model inputs of ``min(n, len(rows))`` of ``rows``, spread
    over the trials (in order of appearance) before over the frames: ``n`` trials evenly spaced
    when there are more, else every trial with an equal share of the frames; within a trial its
    frames evenly spaced from a point of its own (the golden-ratio sequence over the picks, so
    that empty, half-full and full frames all occur whatever the trials' order). So a long
    trial among short ones counts as one trial, the way the trainer samples a few frames of
    every trial rather than every frame. Fewer images only where a trial has fewer frames than
    its share. None for a model without an image branch or no rows."""
    rows = np.asarray(rows, dtype=np.int64)
    if not info.config.uses_image or rows.size == 0:
        return None
    trials = data.rows_by_trial(rows)
    k = min(n, rows.size)
    which = (np.arange(k) * len(trials)) // k
    picked: list[int] = []
    for t in np.unique(which):
        first = int(np.flatnonzero(which == t)[0])
        share = int((which == t).sum())
        frames = trials[t]
        phase = (first * _GOLDEN) % 1.0
        picked += [int(frames[int((phase + j) / share * len(frames))]) for j in range(share)]
    chosen = list(dict.fromkeys(picked))  # a trial shorter than its share gives fewer
    return torch.stack([model_image(stored_image(data.pairs, r), info) for r in chosen])


_GOLDEN = (5**0.5 - 1) / 2
