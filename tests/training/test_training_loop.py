"""The training loop: every variant learns, runs are reproducible, interrupted runs resume, and
the evaluation goes through the serving path."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from labeling.contract import volume_to_label
from tests.support.training import write_dataset
from tests.training.tiny import tiny_preset, tiny_spec
from training.data import LoadedDataset, load_dataset
from training.ddp import DistContext
from training.inference import predict_batch
from training.model import MODALITIES, TASKS
from training.presets import Preset
from training.train import FitSpec, error_sums, fit, predict_rows


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> LoadedDataset:
    root = tmp_path_factory.mktemp("ds") / "dataset"
    return load_dataset(write_dataset(root, n_trials=6, pairs_per_trial=4, image_size=24))


def spec_for(modality: str, task: str, preset: Preset, data: LoadedDataset) -> FitSpec:
    return tiny_spec(
        data,
        modality,
        task,
        preset,
        seed=7,
        autocast=preset.bf16_cpu,
        show_progress=False,
        state_every_s=0.0,
    )


def split(data: LoadedDataset) -> tuple[np.ndarray, np.ndarray]:
    trial = np.array([int(t.split("-")[1]) for t in data.pairs.trial_id])
    return np.flatnonzero(trial % 3 != 1), np.flatnonzero(trial % 3 == 1)


def _variant(modality: str, task: str) -> object:
    """A ResNet variant takes about a second: the fast subset keeps the one that has both
    branches and both heads (fused-multi); the tactile-only ones take milliseconds."""
    quick = modality == "tactile" or (modality, task) == ("fused", "multi")
    return pytest.param(modality, task, marks=() if quick else pytest.mark.slow)


@pytest.mark.parametrize(
    ("modality", "task"), [_variant(modality, task) for modality in MODALITIES for task in TASKS]
)
def test_every_variant_trains_and_its_loss_falls(
    data: LoadedDataset, modality: str, task: str
) -> None:
    train, test = split(data)
    # tactile-only models are tiny: more steps, still milliseconds
    # four Adam steps; lr 1e-4 keeps the 100 * MSE term from overshooting on a fresh ResNet
    preset = tiny_preset(epochs=30, lr=1e-2) if modality == "tactile" else tiny_preset(lr=1e-4)
    model, info, history = fit(
        data, train, None, spec=spec_for(modality, task, preset, data), label="t", ctx=DistContext()
    )
    assert len(history) == preset.epochs
    assert history[-1]["train_loss"] < 0.9 * history[0]["train_loss"], [
        h["train_loss"] for h in history
    ]
    assert all(h["train_images"] == len(train) for h in history)
    images = [data.pairs.image_jpeg[r] for r in test[:5]]
    volumes, probs = predict_batch(model, info, images, data.pairs.tactile_ut[test[:5]])
    assert volumes.shape == (5,) and np.all((volumes >= 0) & (volumes <= info.max_volume_ml))
    assert (probs is not None) == info.config.has_cls
    if probs is not None:
        assert probs.shape == (5, data.manifest.n_classes)
        assert np.allclose(probs.sum(1), 1.0, atol=1e-5)
    if task == "cls":  # a classifier predicts bin centres
        assert set(np.round(volumes % 10, 6)) <= {5.0}
    # statistics from the training rows only
    assert np.allclose(info.tactile_mean, data.pairs.tactile_ut[train].mean(0), atol=1e-3)
    assert not np.allclose(info.tactile_mean, data.pairs.tactile_ut.mean(0), atol=1e-3)


def _weights(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in model.state_dict().items()}


class _Stop(Exception):
    pass


@pytest.mark.slow
def test_a_run_is_reproducible_and_an_interrupted_one_resumes_to_the_same_weights(
    data: LoadedDataset, tmp_path: Path
) -> None:
    train, test = split(data)
    preset = tiny_preset(epochs=2, frames_per_trial=3, batch_size=12)
    spec = spec_for("vision", "multi", preset, data)
    first, _, hist_a = fit(data, train, test, spec=spec, label="r", ctx=DistContext())

    def stop_after_first(epoch: int) -> None:
        if epoch == 0:
            raise _Stop

    state = tmp_path / "last.pt"
    with pytest.raises(_Stop):
        fit(
            data,
            train,
            test,
            spec=spec,
            label="r",
            ctx=DistContext(),
            state_path=state,
            signature="s",
            on_epoch_end=stop_after_first,
        )
    assert state.exists()
    resumed, _, hist_b = fit(
        data, train, test, spec=spec, label="r", ctx=DistContext(), state_path=state, signature="s"
    )
    a, b = _weights(first), _weights(resumed)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a), "resumed weights differ"
    assert [h["train_loss"] for h in hist_a] == [h["train_loss"] for h in hist_b]
    # another seed changes the result, so the equality above is not vacuous
    other, _, _ = fit(data, train, test, spec=replace(spec, seed=8), label="r", ctx=DistContext())
    assert not torch.equal(_weights(other)["image_fc.weight"], a["image_fc.weight"])


def test_held_out_metrics_equal_what_the_serving_path_predicts(data: LoadedDataset) -> None:
    train, test = split(data)
    spec = spec_for("fused", "multi", tiny_preset(epochs=1), data)
    model, info, _ = fit(data, train, None, spec=spec, label="e", ctx=DistContext())
    pred, correct = predict_rows(
        model, info, data, test, ctx=DistContext(), batch_size=5, num_workers=0
    )
    sums = error_sums(data, test, pred, correct)
    assert sums.n == len(test)
    volumes, probs = predict_batch(
        model, info, [data.pairs.image_jpeg[r] for r in test], data.pairs.tactile_ut[test]
    )
    assert probs is not None
    truth = data.pairs.volume_ml[test]
    assert sums.mae == pytest.approx(float(np.abs(volumes - truth).mean()), abs=1e-4)
    labels = [volume_to_label(v, info.max_volume_ml) for v in truth]
    assert sums.accuracy == pytest.approx(float(np.mean(probs.argmax(1) == labels)))
