"""The calibration images a checkpoint carries: training frames spread over trials and over each
trial's course, as the network sees them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.support.training import write_dataset
from tests.training.tiny import tiny_spec
from training.calibration import calibration_images
from training.data import LoadedDataset, load_dataset
from training.inference import model_image
from training.train import make_info


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> LoadedDataset:
    root = tmp_path_factory.mktemp("cal") / "ds"
    return load_dataset(write_dataset(root, n_trials=4, pairs_per_trial=6, image_size=24))


def _rows_of(images: torch.Tensor, data: LoadedDataset, info: object) -> list[int]:
    """Which dataset rows the images are (each row's model input is distinct here)."""
    every = torch.stack([model_image(j, info) for j in data.pairs.image_jpeg])  # type: ignore[arg-type]
    return [int(np.flatnonzero([torch.equal(im, e) for e in every])[0]) for im in images]


def test_one_frame_per_trial_spread_over_the_trials_and_over_each_trials_course(
    data: LoadedDataset,
) -> None:
    rows = np.arange(len(data.pairs))
    info = make_info(data, rows, tiny_spec(data, "fused", "multi"))
    trial = data.pairs.trial_id
    four = calibration_images(data, rows, info, n=4)
    assert four is not None and four.dtype == torch.uint8
    assert tuple(four.shape) == (4, 3, *info.input_hw)
    picked = _rows_of(four, data, info)
    assert len({trial[r] for r in picked}) == 4  # every trial once
    position = [int(r - np.flatnonzero(trial == trial[r])[0]) for r in picked]
    assert len(set(position)) >= 3  # not the same point of every trial
    # more images asked than trials: trials repeat, at other points; never more than the rows
    many = calibration_images(data, rows, info, n=12)
    assert many is not None and many.shape[0] == 12
    assert len(set(_rows_of(many, data, info))) == 12
    every = calibration_images(data, rows, info, n=100)
    assert every is not None and every.shape[0] <= len(rows)
    # only the rows given (a fold's training rows), and nothing for a model without images
    first_two = rows[np.isin(trial, np.unique(trial)[:2])]
    part = calibration_images(data, first_two, info, n=4)
    assert part is not None and set(_rows_of(part, data, info)) <= set(first_two.tolist())
    # a long trial among short ones (a fill among static trials) is one trial, not most rows
    starts = [int(np.flatnonzero(trial == t)[0]) for t in np.unique(trial)]
    uneven = np.array([*range(starts[0], starts[0] + 6), *starts[1:]])
    spread = calibration_images(data, uneven, info, n=4)
    assert spread is not None and len({trial[r] for r in _rows_of(spread, data, info)}) == 4
    tactile = make_info(data, rows, tiny_spec(data, "tactile", "reg"))
    assert calibration_images(data, rows, tactile) is None
    assert calibration_images(data, rows[:0], info) is None
