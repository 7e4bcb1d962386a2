"""The novelty score: calibrated on held-out folds, stored in the checkpoint, and a skin the
model never saw flagged where its own skin's other trials are not."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from replay.estimator import Estimator
from replay.eval_cli import main as eval_main
from training.checkpoint import ModelInfo, load_checkpoint, save_checkpoint
from training.folds import grouped_folds
from training.novelty import NOVELTY_LEVEL, Gaussian, Novelty, calibrate

DIM = 28


def _skin(rng: np.random.Generator, n: int, mixing: np.ndarray) -> np.ndarray:
    """Frames near a 3-dimensional surface (volume, grip, pad position) through one skin's
    response ``mixing``, plus sensor noise."""
    latent = rng.normal(size=(n, 3))
    return latent @ mixing + 0.05 * rng.normal(size=(n, DIM))


def _folds(n: int, k: int = 3) -> list[tuple[np.ndarray, np.ndarray]]:
    rows = np.arange(n)
    return [(rows[rows % k != i], rows[rows % k == i]) for i in range(k)]


def test_held_out_frames_of_the_same_skin_pass_and_another_skins_are_flagged() -> None:
    rng = np.random.default_rng(1)
    mixing = rng.normal(size=(3, DIM))
    train = _skin(rng, 3000, mixing)
    novelty = Novelty.build(train, _folds(len(train)))
    same = novelty.scores(_skin(rng, 1000, mixing))
    other = novelty.scores(_skin(rng, 1000, mixing + 0.3 * rng.normal(size=(3, DIM))))
    assert np.mean(same > novelty.threshold) < 0.03  # about 1 - NOVELTY_LEVEL
    assert np.mean(other > novelty.threshold) > 0.95


def test_the_threshold_is_the_level_quantile_of_the_held_out_scores() -> None:
    rng = np.random.default_rng(2)
    x = rng.normal(size=(600, 4))
    folds = _folds(len(x), 2)
    held = np.concatenate([Gaussian.fit(x[tr]).score(x[te]) for tr, te in folds])
    assert calibrate(x, folds) == pytest.approx(np.quantile(held, NOVELTY_LEVEL))
    assert calibrate(x, folds, method="zmax") == pytest.approx(
        np.quantile(np.max(np.abs(np.concatenate([x[te] for _, te in folds])), axis=1), 0.99)
    )


def test_a_checkpoints_novelty_survives_the_round_trip_and_a_damaged_one_is_refused(
    tmp_path: Path,
) -> None:
    from tests.support.replay import tiny_checkpoint

    src = tiny_checkpoint(tmp_path)
    model, info = load_checkpoint(src)
    rng = np.random.default_rng(3)
    x = rng.normal(size=(200, 27))
    info.novelty = Novelty.build(x, _folds(200)).to_dict()
    info.skins = ["sim-skin-1"]
    raw = info.to_dict()
    assert ModelInfo.from_dict(json.loads(json.dumps(raw))).novelty == info.novelty
    bad = dict(raw, novelty={**raw["novelty"], "threshold": -1.0})
    with pytest.raises(ValueError, match="novelty threshold"):
        ModelInfo.from_dict(bad)
    path = tmp_path / "novel.ckpt"
    save_checkpoint(path, model, info)
    assert load_checkpoint(path)[1].skins == ["sim-skin-1"]


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The simulated tactile checkpoint with a novelty calibration made on its dataset's folds,
    as vt-train makes it, and that dataset."""
    from tests.support.replay import sim_tactile_checkpoint
    from training.data import load_dataset
    from training.experiment import describe_inputs

    root = tmp_path_factory.mktemp("novelty")
    src = sim_tactile_checkpoint(root)
    dataset = src.parent / "dataset"
    data = load_dataset(dataset)
    model, info = load_checkpoint(src)
    pairs = data.pairs
    folds = grouped_folds(pairs.trial_id, pairs.volume_ml, k=2, seed=0)
    describe_inputs(info, data, folds)
    out = root / "calibrated.ckpt"
    save_checkpoint(out, model, info)
    return out, dataset


def test_vt_eval_reports_the_keys_and_the_novelty_of_the_training_rig(
    calibrated: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt, dataset = calibrated
    report = tmp_path / "eval.json"
    assert eval_main([str(dataset), "--model", str(ckpt), "--json", str(report)]) == 0
    out = capsys.readouterr().out
    assert "vt-eval:" in out and "MAE" in out
    rep = json.loads(report.read_text())
    assert {"mae_ml", "interval_coverage", "novel_fraction", "trials", "pairs", "per_trial"} <= set(
        rep
    )
    assert rep["trials"] == len(rep["per_trial"]) == 2
    assert {"trial_id", "mae_ml", "novel_fraction"} <= set(rep["per_trial"][0])
    assert rep["skins"] == rep["model_skins"] == Estimator.load(ckpt).skins
    assert rep["unfamiliar_skins"] == []
    # its own training frames: few flagged (the threshold lets 99 % of held-out frames through)
    assert rep["novel_fraction"] is not None and rep["novel_fraction"] < 0.1


def test_vt_eval_refuses_bad_input_in_one_line_and_writes_nothing(
    calibrated: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt, dataset = calibrated
    report = tmp_path / "none.json"
    assert eval_main([str(tmp_path / "missing"), "--model", str(ckpt), "--json", str(report)]) == 2
    assert eval_main([str(dataset), "--model", str(dataset), "--json", str(report)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("vt-eval: error:") for line in err)
    assert not report.exists()
