"""Images read from the trial files on demand (training.image_store): the same bytes, the same
batches as images held in memory, rows without an image, files laid out otherwise."""

from __future__ import annotations

import pickle
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from labeling.contract import trial_files
from schemas.errors import DatasetError
from tests.support.training import write_dataset
from training.data import LoadedDataset, load_dataset
from training.image_store import IN_ROW_GROUP, NO_IMAGE, ImageStore
from training.loader import PairSet, epoch_rows, make_loader


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> LoadedDataset:
    root = tmp_path_factory.mktemp("ds") / "dataset"
    return load_dataset(write_dataset(root, n_trials=5, pairs_per_trial=6, image_size=32))


def _in_memory(data: LoadedDataset) -> list[bytes | None]:
    """The images as load_dataset held them before: every trial's column, read whole."""
    files = trial_files(data.root, data.manifest)
    return [b for f in files for b in pq.read_table(f, columns=["image_jpeg"])[0].to_pylist()]


def test_the_store_reads_the_bytes_of_the_files(data: LoadedDataset) -> None:
    store = data.pairs.image_jpeg
    assert isinstance(store, ImageStore)
    assert (store.lengths > 0).all()  # every row located in its file: read with one pread
    want = _in_memory(data)
    assert store == want and list(store) == want and store[-1] == want[-1]
    assert store[3:7] == want[3:7]
    clone = pickle.loads(pickle.dumps(store))  # what a loader worker gets
    assert clone == want and len(pickle.dumps(store)) < 2_000 + 16 * len(store)
    with pytest.raises(IndexError):
        store[len(store)]


@pytest.mark.parametrize("workers", [0, 1])
def test_batches_equal_those_of_images_in_memory(data: LoadedDataset, workers: int) -> None:
    """Regression for streaming: the loader's batches for a seed are what they were when
    load_dataset held every JPEG."""
    memory = replace(data.pairs, image_jpeg=ImageStore.in_memory(_in_memory(data)))
    rng = np.random.default_rng(3)
    rows = epoch_rows(data.rows_by_trial(), frames_per_trial=4, rng=rng)
    offsets = rng.integers(0, 9, size=(len(rows), 2))
    gains = rng.uniform(0.8, 1.2, size=(len(rows), 3)).astype(np.float32)

    def batches(pairs: object) -> list[list[torch.Tensor]]:
        dataset = PairSet(
            pairs,  # type: ignore[arg-type]
            rows,
            input_size=24,
            stored_size=(32, 32),
            with_images=True,
            offsets=offsets,
            pad=4,
            gains=gains,
        )
        return [list(b) for b in make_loader(dataset, batch_size=4, num_workers=workers)]

    got, want = batches(data.pairs), batches(memory)
    assert len(got) == len(want) == -(-len(rows) // 4)
    for a, b in zip(got, want, strict=True):
        assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_a_file_laid_out_otherwise_reads_through_pyarrow(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds", n_trials=2, pairs_per_trial=5, image_size=16)
    first = trial_files(root, load_dataset(root).manifest)[0]
    table = pq.read_table(first)
    pq.write_table(table, first, compression="zstd", row_group_size=2)  # not the labeler's
    data = load_dataset(root)
    store = data.pairs.image_jpeg
    assert isinstance(store, ImageStore)
    assert (store.lengths[:5] == IN_ROW_GROUP).all() and (store.lengths[5:] > 0).all()
    assert store == _in_memory(data)
    assert store[4] == table.column("image_jpeg")[4].as_py()


def test_rows_without_an_image_read_as_none(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds", n_trials=2, pairs_per_trial=3, image_size=16)
    path = trial_files(root, load_dataset(root).manifest)[1]
    table = pq.read_table(path)
    column = table.schema.get_field_index("image_jpeg")
    nulls = table.column("image_jpeg").to_pylist()
    nulls[1] = None
    table = table.set_column(column, table.schema.field(column), pa.array(nulls, pa.binary()))
    pq.write_table(table, path, compression="none", use_dictionary=False)
    store = load_dataset(root).pairs.image_jpeg
    assert store[4] is None and store.lengths[4] == NO_IMAGE
    assert store[3] == nulls[0] and store[5] == nulls[2]


def test_a_file_changed_since_loading_is_refused(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds", n_trials=2, pairs_per_trial=3, image_size=16)
    data = load_dataset(root)
    path = trial_files(root, data.manifest)[0]
    pq.write_table(pq.read_table(path).slice(1), path, compression="none", use_dictionary=False)
    with pytest.raises(DatasetError, match="changed since the dataset was loaded"):
        data.pairs.image_jpeg[0]
    assert data.pairs.image_jpeg[3] is not None  # the other trial's file is as it was
