"""The single preprocessing path: geometry, crops, the camera region, normalisation, the tactile
input (raw or tared) and its statistics."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from labeling.cli import main as label_main
from labeling.contract import COMMAND_COLUMNS, fit_image, trial_files
from schemas.errors import ConfigError, DatasetError
from tests.support.datasets import manifest_as_1_0
from tests.support.labels import Synth, write_trial
from tests.support.training import draw_frame, write_dataset
from training.data import (
    load_dataset,
    manifest_trials_without_baseline,
    tactile_inputs,
    trials_without_baseline,
)
from training.loader import PairSet
from training.preprocess import (
    IMAGE_MEAN,
    IMAGE_STD,
    decode_image,
    normalise_images,
    normalise_tactile,
    prepare_image,
    prepare_tactile,
    random_crop_image,
    resize_size_for,
    tactile_input,
    tactile_stats,
)


def test_the_papers_geometry() -> None:
    assert resize_size_for(224) == 256
    assert resize_size_for(96) == 110
    frame = draw_frame(80.0, 150.0, 256, np.random.default_rng(0))
    out = prepare_image(frame, input_size=224)
    assert out.dtype == torch.uint8 and out.shape == (3, 224, 224)
    rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
    assert torch.equal(out, torch.from_numpy(rgb[16:240, 16:240].transpose(2, 0, 1).copy()))


def test_the_centre_crop_is_the_random_crop_at_the_centre() -> None:
    frame = draw_frame(40.0, 150.0, 64, np.random.default_rng(1))
    ok, jpeg = cv2.imencode(".jpg", frame)
    assert ok
    centre = prepare_image(jpeg.tobytes(), input_size=48, stored_size=(64, 64))
    margin = resize_size_for(48) - 48
    assert torch.equal(
        centre,
        random_crop_image(
            jpeg.tobytes(), input_size=48, stored_size=(64, 64), top=margin // 2, left=margin // 2
        ),
    )
    assert not torch.equal(
        centre,
        random_crop_image(jpeg.tobytes(), input_size=48, stored_size=(64, 64), top=0, left=margin),
    )
    with pytest.raises(ValueError, match="outside"):
        random_crop_image(
            jpeg.tobytes(), input_size=48, stored_size=(64, 64), top=margin + 1, left=0
        )


@pytest.mark.parametrize("fit", ["squash", "crop"])
def test_a_raw_camera_frame_goes_through_the_labelers_fit(fit: str) -> None:
    raw = np.random.default_rng(2).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    stored = fit_image(raw, size=(32, 32), fit=fit)
    assert torch.equal(
        prepare_image(raw, input_size=16, stored_size=(32, 32), image_fit=fit),
        prepare_image(stored, input_size=16, stored_size=(32, 32), image_fit=fit),
    )


def test_bad_images_are_value_errors() -> None:
    with pytest.raises(ValueError, match="not a decodable image"):
        decode_image(b"\xff\xd8 not really")
    with pytest.raises(ValueError, match="BGR uint8"):
        decode_image(np.zeros((4, 4), np.uint8))


def test_image_normalisation_uses_imagenet_statistics() -> None:
    x = torch.full((1, 3, 2, 2), 255, dtype=torch.uint8)
    out = normalise_images(x, channels_last=True)
    expected = (1.0 - torch.tensor(IMAGE_MEAN)) / torch.tensor(IMAGE_STD)
    assert torch.allclose(out[0, :, 0, 0], expected)
    assert out.is_contiguous(memory_format=torch.channels_last)
    with pytest.raises(ValueError, match="uint8"):
        normalise_images(x.float())


def test_tactile_z_score_with_a_floor_for_constant_channels() -> None:
    values = np.random.default_rng(3).normal(10, 2, (200, 27)).astype(np.float32)
    values[:, 5] = 7.0
    mean, std = tactile_stats(values)
    assert std[5] == pytest.approx(1e-3) and mean[5] == pytest.approx(7.0)
    z = normalise_tactile(values, mean, std)
    assert z.dtype == torch.float32 and z.shape == (200, 27)
    assert torch.allclose(z.mean(0), torch.zeros(27), atol=1e-4)
    assert torch.all(z[:, 5] == 0)
    with pytest.raises(ValueError, match="27"):
        normalise_tactile(np.zeros((2, 26)), mean, std)


# -- the camera region: a raw frame in replay gets the labeler's geometry ---------------------


@pytest.fixture(scope="module")
def roi_dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Synth]:
    """A labeled trial of 640 x 480 frames whose log names the cup's region."""
    root = tmp_path_factory.mktemp("roi")
    synth = write_trial(
        root / "raw" / "t.mcap",
        hold_s=1.0,
        image_size=(640, 480),
        camera_roi_px=ROI,
        keep_frames=True,
    )
    assert label_main([str(synth.path), "--out", str(root / "ds"), "-q"]) == 0
    return root / "ds", synth


ROI = [
    232,
    120,
    176,
    300,
]  # [x, y, width, height]: the cup of tests.support.labels' 640 x 480 scene


@pytest.mark.parametrize("fit", ["squash", "crop"])
def test_a_raw_frame_through_prepare_image_equals_the_stored_pair_up_to_jpeg(
    roi_dataset: tuple[Path, Synth], fit: str, tmp_path: Path
) -> None:
    dataset, synth = roi_dataset
    if fit == "crop":  # the same log labeled with the other fit
        dataset = tmp_path / "crop"
        assert label_main([str(synth.path), "--out", str(dataset), "-q", "--image-fit", fit]) == 0
    data = load_dataset(dataset)
    m = data.manifest
    assert m.image_roi_px == ROI and m.image_fit == fit
    table = pq.read_table(trial_files(dataset, m)[0], columns=["image_time_ns"])
    for row, t in list(enumerate(table.column("image_time_ns").to_pylist()))[::7]:
        raw = synth.frames[synth.camera_ns.index(t)]
        geometry = {"input_size": 96, "stored_size": m.image_size, "image_fit": fit}
        stored = prepare_image(data.pairs.image_jpeg[row], **geometry, roi_px=m.image_roi_px)
        live = prepare_image(raw, **geometry, roi_px=m.image_roi_px)
        whole = prepare_image(raw, **geometry, roi_px=None)
        diff = (live.int() - stored.int()).abs().float()
        assert diff.mean() < 1.5 and diff.max() <= 40, (diff.mean(), diff.max())  # JPEG only
        assert (whole.int() - stored.int()).abs().float().mean() > 10  # the region matters


def test_the_region_is_not_applied_twice_to_a_stored_image() -> None:
    stored = np.random.default_rng(5).integers(0, 255, (32, 32, 3), dtype=np.uint8)
    geometry = {"input_size": 16, "stored_size": (32, 32)}
    assert torch.equal(
        prepare_image(stored, **geometry, roi_px=[4, 4, 12, 12]),  # type: ignore[arg-type]
        prepare_image(stored, **geometry),  # type: ignore[arg-type]
    )
    raw = np.zeros((48, 64, 3), np.uint8)
    with pytest.raises(ValueError, match="less than 8 x 8"):
        prepare_image(raw, **geometry, roi_px=[60, 40, 30, 30])  # type: ignore[arg-type]


# -- the tactile input ------------------------------------------------------------------------


@settings(max_examples=50, deadline=None)
@given(
    n=st.integers(1, 12),
    seed=st.integers(0, 1000),
    per_row=st.booleans(),
)
def test_prepare_tactile_is_tactile_input_then_the_z_score(
    n: int, seed: int, per_row: bool
) -> None:
    rng = np.random.default_rng(seed)
    values = rng.normal(100, 30, (n, 27)).astype(np.float32)
    baseline = rng.normal(90, 10, (n, 27) if per_row else (27,)).astype(np.float32)
    mean, std = rng.normal(0, 5, 27), rng.uniform(1, 9, 27)
    tared = prepare_tactile(values, baseline, mode="tared", mean=mean, std=std)
    want = (values - baseline - mean.astype(np.float32)) / std.astype(np.float32)
    assert torch.allclose(tared, torch.from_numpy(want.astype(np.float32)), atol=1e-5)
    assert torch.equal(
        tared, normalise_tactile(tactile_input(values, baseline, "tared"), mean, std)
    )
    raw = prepare_tactile(torch.from_numpy(values), None, mode="raw", mean=mean, std=std)
    assert torch.equal(raw, normalise_tactile(values, mean, std))
    # a raw model ignores a baseline it is given
    assert torch.equal(raw, prepare_tactile(values, baseline, mode="raw", mean=mean, std=std))


def test_a_tared_input_needs_a_finite_baseline_of_the_right_shape() -> None:
    values = np.ones((3, 27), np.float32)
    stats = {"mean": np.zeros(27), "std": np.ones(27)}
    with pytest.raises(ValueError, match="needs the trial's pre-contact baseline"):
        prepare_tactile(values, None, mode="tared", **stats)
    with pytest.raises(ValueError, match="not finite"):
        prepare_tactile(values, np.full(27, np.nan), mode="tared", **stats)
    with pytest.raises(ValueError, match=r"baseline of shape \(2, 27\)"):
        prepare_tactile(values, np.zeros((2, 27)), mode="tared", **stats)
    with pytest.raises(ValueError, match="tactile input 'zeroed'"):
        prepare_tactile(values, None, mode="zeroed", **stats)


# -- the dataset's baselines ------------------------------------------------------------------


def test_tactile_inputs_are_the_values_minus_each_rows_trial_baseline(tmp_path: Path) -> None:
    data = load_dataset(write_dataset(tmp_path / "ds", n_trials=4, pairs_per_trial=3))
    p = data.pairs
    assert p.tactile_baseline_ut.shape == (12, 27) and p.tactile_baseline_ut.dtype == np.float32
    rows = np.array([0, 4, 11])
    tared = tactile_inputs(p, rows, "tared")
    assert tared.dtype == np.float32
    assert np.array_equal(tared, p.tactile_ut[rows] - p.tactile_baseline_ut[rows])
    assert np.array_equal(tactile_inputs(p, rows, "raw"), p.tactile_ut[rows])
    # one baseline per trial
    for t in set(p.trial_id.tolist()):
        assert len({tuple(b) for b in p.tactile_baseline_ut[p.trial_id == t]}) == 1
    # the dataset loader yields the input the model sees
    ds = PairSet(
        p, rows, input_size=16, stored_size=(48, 48), with_images=False, tactile_input="tared"
    )
    assert torch.equal(ds[1][1], torch.from_numpy(tared[1]))
    assert np.array_equal(ds.baseline_ut, p.tactile_baseline_ut[rows])
    with pytest.raises(ConfigError, match="tactile input 'zeroed'"):
        tactile_inputs(p, rows, "zeroed")


def test_tared_is_refused_on_trials_without_a_baseline_naming_how_many(tmp_path: Path) -> None:
    root = write_dataset(
        tmp_path / "ds", n_trials=5, pairs_per_trial=2, without_baseline=frozenset({1, 3})
    )
    data = load_dataset(root)
    assert trials_without_baseline(data.pairs) == ["trial-001", "trial-003"]
    with pytest.raises(DatasetError, match=r"^2 of 5 trials have no pre-contact baseline") as err:
        tactile_inputs(data.pairs, None, "tared")
    assert "\n" not in str(err.value) and "--tactile raw" in str(err.value)
    # rows of trials that have one are fine, and so is the raw input
    rows = np.flatnonzero(np.isin(data.pairs.trial_id, ["trial-000", "trial-002"]))
    assert tactile_inputs(data.pairs, rows, "tared").shape == (4, 27)
    assert tactile_inputs(data.pairs, None, "raw").shape == (10, 27)
    assert manifest_trials_without_baseline(data.manifest) == ["trial-001", "trial-003"]


def test_a_dataset_1_0_without_the_baseline_column_still_reads(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds", n_trials=3, pairs_per_trial=2)
    for path in (root / "trials").glob("*.parquet"):
        pq.write_table(pq.read_table(path).drop_columns(["tactile_baseline_ut"]), path)
    manifest_as_1_0(root, counts={})
    data = load_dataset(root)
    assert data.pairs.tactile_baseline_ut.shape == (6, 27)
    assert np.isnan(data.pairs.tactile_baseline_ut).all()
    assert np.array_equal(tactile_inputs(data.pairs, None, "raw"), data.pairs.tactile_ut)
    with pytest.raises(DatasetError, match="3 of 3 trials"):
        tactile_inputs(data.pairs, None, "tared")
    assert len(manifest_trials_without_baseline(data.manifest)) == 3


def test_a_dataset_1_3_without_the_command_columns_still_reads(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds", n_trials=2, pairs_per_trial=3)
    want = load_dataset(root).pairs
    images = list(want.image_jpeg)
    for path in (root / "trials").glob("*.parquet"):
        table = pq.read_table(path).drop_columns(list(COMMAND_COLUMNS))
        pq.write_table(table, path)
    got = load_dataset(root).pairs
    assert np.array_equal(got.tactile_ut, want.tactile_ut) and got.image_jpeg == images


def test_the_dataset_check_refuses_baselines_of_the_wrong_shape(tmp_path: Path) -> None:
    from training.data import _check_values

    root = write_dataset(tmp_path / "ds", n_trials=2, pairs_per_trial=2)
    data = load_dataset(root)
    p = data.pairs
    good = p.tactile_baseline_ut
    for bad, message in (
        (good[:, :26], r"baselines of shape \(4, 26\)"),
        (good[:3], r"baselines of shape \(3, 27\)"),
        (np.where(np.arange(27) == 4, np.nan, good).astype(np.float32), "some channels only"),
    ):
        p.tactile_baseline_ut = bad
        with pytest.raises(DatasetError, match=message):
            _check_values(root, p, data.manifest)
    p.tactile_baseline_ut = good
    # a baseline column of another type is refused by the schema check
    victim = sorted((root / "trials").glob("*.parquet"))[0]
    table = pq.read_table(victim)
    column = pa.array(table.column("tactile_baseline_ut").to_pylist(), pa.list_(pa.float64()))
    index = table.schema.get_field_index("tactile_baseline_ut")
    pq.write_table(table.set_column(index, "tactile_baseline_ut", column), victim)
    with pytest.raises(DatasetError, match="column 'tactile_baseline_ut' is list<"):
        load_dataset(root)
