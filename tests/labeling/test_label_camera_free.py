"""Logs without a camera (``vt-record --no-camera``) label into rows of tactile frames without
an image, which tactile models train on and the models that read the camera refuse."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pyarrow.parquet as pq
import pytest

from labeling.cli import main as label_main
from labeling.contract import ARROW_SCHEMA, DATASET_VERSION, read_manifest
from labeling.export_cli import main as export_main
from recorder.cli import record_main
from replay.eval_cli import score_dataset
from schemas.errors import ConfigError
from tests.support.train_cli import train_argv, write_tiny_preset
from training.cli import main as train_main
from training.data import load_dataset

SHORT = ["--rig", "sim", "-q", "--hold-s", "1", "--seed", "3"]


@pytest.fixture(scope="module")
def raw(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two short camera-free static trials and one with a camera, in two batches."""
    root = tmp_path_factory.mktemp("camera_free")
    assert record_main([*SHORT, "--no-camera", "--trials", "2", "--out", str(root / "free")]) == 0
    assert record_main([*SHORT, "--trials", "1", "--out", str(root / "cam")]) == 0
    return root


@pytest.fixture(scope="module")
def dataset(raw: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ds") / "free"
    assert label_main([str(raw / "free"), "--out", str(out), "-q"]) == 0
    return out


def test_camera_free_trials_label_into_rows_without_images(
    raw: Path, dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    manifest = read_manifest(dataset)
    assert manifest.dataset_version == DATASET_VERSION == "1.4"
    assert not manifest.has_images and manifest.n_pairs > 0
    assert json.loads((dataset / "manifest.json").read_text())["has_images"] is False
    assert len(manifest.trials_without_images) == len(manifest.trials) == 2
    assert manifest.counts["no_image"] == manifest.n_pairs
    for entry in manifest.trials:
        c = entry.counts
        assert (c["paired"], c["unpaired"], entry.pairing_rate) == (0, 0, 0.0)
        assert entry.n_pairs == c["no_image"] > 0 and entry.note == ""
        assert entry.n_tactile == entry.n_pairs + entry.n_unpaired + entry.n_filtered
        table = pq.read_table(dataset / entry.file)
        assert table.schema.equals(ARROW_SCHEMA, check_metadata=False)
        assert table.column("image_jpeg").null_count == table.num_rows == entry.n_pairs
        assert table.column("image_time_ns").null_count == table.num_rows
        tactile = np.asarray(table.column("tactile_ut").to_pylist())
        assert tactile.shape == (entry.n_pairs, 27) and np.isfinite(tactile).all()
    assert "images: none (recorded without a camera)" in (dataset / "README.md").read_text()
    # The run's lines say so; a dataset mixing both keeps both and says which.
    mixed = tmp_path / "mixed"
    assert label_main([str(raw), "--out", str(mixed)]) == 0
    out = capsys.readouterr().out
    assert out.count("no camera: tactile only") == 2 and "(2 trials without images)" in out
    both = read_manifest(mixed)
    assert not both.has_images and len(both.trials_without_images) == 2 == len(both.trials) - 1
    with_camera = next(e for e in both.trials if e.trial_id not in both.trials_without_images)
    assert with_camera.counts["no_image"] == 0 and with_camera.counts["paired"] > 0


def test_a_tactile_model_trains_on_it_and_the_camera_models_are_refused(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    preset = write_tiny_preset(tmp_path / "tiny.toml")
    run = tmp_path / "run"
    assert train_main([*train_argv(dataset, run, preset), "-q"]) == 0
    assert (run / "tactile-reg" / "model.ckpt").is_file()
    capsys.readouterr()
    for modality in ("vision", "fused", "all"):
        refused = tmp_path / f"run-{modality}"
        argv = train_argv(dataset, refused, preset)
        argv[argv.index("--modality") + 1] = modality
        assert train_main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err, err
        assert "2 of 2 trials have no images" in err and "--modality tactile" in err
        assert not refused.exists(), "a refused run writes nothing"


def test_the_loader_export_and_eval_read_it(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = load_dataset(dataset)
    assert len(data.pairs) == data.manifest.n_pairs
    assert all(b is None for b in data.pairs.image_jpeg)
    out = tmp_path / "lerobot"
    assert export_main([str(dataset), "--out", str(out), "-q"]) == 0
    info = json.loads((out / "meta" / "info.json").read_text())
    assert "observation.images.camera" not in info["features"]
    assert "observation.state" in info["features"]
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert "observation.images.camera" not in stats
    camera_model = SimpleNamespace(uses_image=True, model_id="vision-reg-x")
    with pytest.raises(ConfigError, match=r"2 of 2 trials have no images .* vision-reg-x reads"):
        score_dataset(camera_model, dataset)


def test_a_run_that_yields_no_rows_is_exit_1_with_one_line(
    raw: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The stable window opens 30 s after the hold starts: no trial reaches it.
    out = tmp_path / "empty"
    assert label_main([str(raw / "free"), "--out", str(out), "--settle-s", "30", "-q"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("vt-label: no rows: the dataset is empty")
    assert "outside the stable windows" in err
    assert read_manifest(out).n_pairs == 0
