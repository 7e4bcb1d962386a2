"""``vt-train DATASET --finetune CKPT``: a checkpoint adapted to another skin unit."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from schemas.tactile import N_CHANNELS
from tests.support.errors import assert_one_line_error
from tests.support.train_cli import train_argv
from tests.support.training import write_dataset
from training.checkpoint import load_checkpoint, read_info
from training.cli import main
from training.data import load_dataset, tactile_inputs
from training.model import ModelConfig, SkinAdapter, build_model
from training.preprocess import normalise_tactile

# another skin: each channel reads the same load with another gain, some with the sign flipped
OTHER_GAIN = np.linspace(0.2, 1.0, N_CHANNELS) * np.tile([1.6, -0.7, 1.2], 9)


@pytest.fixture(scope="module")
def parent(tiny_dataset: Path, tiny_preset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("parent") / "run"
    assert main(train_argv(tiny_dataset, run, tiny_preset)) == 0
    return run / "tactile-reg" / "model.ckpt"


@pytest.fixture(scope="module")
def other_skin(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(
        tmp_path_factory.mktemp("skin2") / "ds",
        n_trials=6,
        pairs_per_trial=4,
        image_size=24,
        seed=3,
        channel_gain=OTHER_GAIN,
        sensor_id="skin-2",
        trial_prefix="skin2",
    )


def _finetune(dataset: Path, run: Path, ckpt: Path, preset: Path, *extra: str) -> int:
    return main(
        [
            str(dataset),
            "--out",
            str(run),
            "--finetune",
            str(ckpt),
            "--preset",
            str(preset),
            "--folds",
            "2",
            "--threads",
            "1",
            *extra,
        ]
    )


def _mae(ckpt: Path, dataset: Path) -> float:
    model, info = load_checkpoint(ckpt)
    data = load_dataset(dataset)
    x = tactile_inputs(data.pairs, None, info.tactile_input, grip=info.config.tactile_inputs > 27)
    with torch.no_grad():
        out = model(None, normalise_tactile(x, info.tactile_mean, info.tactile_std))
    pred = out["volume"].double().numpy() * info.max_volume_ml
    return float(np.abs(pred - data.pairs.volume_ml).mean())


def test_the_skin_map_starts_at_the_identity() -> None:
    cfg = ModelConfig("tactile", "reg", 15, tactile_branch="poly2", tactile_inputs=28)
    torch.manual_seed(0)
    plain = build_model(cfg).eval()
    adapted = build_model(ModelConfig(**{**cfg.to_dict(), "skin_adapter": True})).eval()
    missing, unexpected = adapted.load_state_dict(plain.state_dict(), strict=False)
    assert sorted(missing) == ["skin_adapter.bias", "skin_adapter.delta"] and not unexpected
    z = torch.randn(5, 28)
    with torch.no_grad():
        assert torch.allclose(plain(None, z)["volume"], adapted(None, z)["volume"])
    mask = SkinAdapter(28).mask
    assert mask.sum() == 9 * 9 + 1  # a 3x3 block per taxel, the grip force's own gain
    assert mask[0, 3] == 0 and mask[27, 0] == 0 and mask[4, 5] == 1


def test_finetuning_adapts_the_parent_to_another_skin_and_records_its_lineage(
    parent: Path,
    other_skin: Path,
    tiny_dataset: Path,
    tiny_preset: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    run = tmp_path / "ft"
    assert _finetune(other_skin, run, parent, tiny_preset) == 0
    assert "tactile-reg fine-tuned from tactile-reg-" in capsys.readouterr().out
    ckpt = run / "tactile-reg" / "model.ckpt"
    info, _ = read_info(ckpt)
    before, _ = read_info(parent)
    assert info.variant == before.variant and info.config.skin_adapter
    assert info.parent_model_id == before.model_id != info.model_id
    assert info.lineage == [
        {"model_id": before.model_id, "dataset_sha256": before.dataset_sha256, "skins": []}
    ]
    assert info.dataset_sha256 == load_dataset(other_skin).manifest_sha256
    assert info.skins == ["skin-2"]
    assert info.tactile_mean == before.tactile_mean  # the map, not new statistics, adapts
    assert info.novelty is not None  # calibrated on the new skin's folds
    record = json.loads((run / "run.json").read_text())
    assert record["config"]["finetune"] == {"path": str(parent), "model_id": before.model_id}
    assert "tactile-reg" in (run / "table.md").read_text()
    # the adapted model reads the new skin far better than its parent
    assert _mae(ckpt, other_skin) < 0.5 * _mae(parent, other_skin)

    again = tmp_path / "ft2"  # a fine-tuned model fine-tunes on: its lineage grows
    assert _finetune(tiny_dataset, again, ckpt, tiny_preset) == 0
    grand, _ = read_info(again / "tactile-reg" / "model.ckpt")
    assert [a["model_id"] for a in grand.lineage] == [info.model_id, before.model_id]


@pytest.mark.parametrize(
    ("extra", "words"),
    [
        (("--modality", "vision"), "keeps its variant"),
        (("--task", "cls"), "keeps its variant"),
        (("--tactile", "tared"), "reads the raw input"),
    ],
)
def test_finetuning_refuses_another_variant_with_one_line(
    parent: Path,
    other_skin: Path,
    tiny_preset: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    extra: tuple[str, ...],
    words: str,
) -> None:
    code = _finetune(other_skin, tmp_path / "ft", parent, tiny_preset, *extra)
    assert_one_line_error(code, capsys.readouterr().err, words)
    assert not (tmp_path / "ft").exists()


def test_finetuning_refuses_a_missing_checkpoint_or_other_labels(
    parent: Path, tiny_preset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = _finetune(tmp_path, tmp_path / "ft", tmp_path / "none.ckpt", tiny_preset)
    assert_one_line_error(code, capsys.readouterr().err, "no such checkpoint")
    other = write_dataset(tmp_path / "ds100", n_trials=4, pairs_per_trial=4, max_volume_ml=100.0)
    code = _finetune(other, tmp_path / "ft", parent, tiny_preset)
    assert_one_line_error(code, capsys.readouterr().err, "label it as the parent's was")
    assert not (tmp_path / "ft").exists()


def test_a_late_fused_model_adapts_its_skin_map_and_image_branch_and_keeps_its_touch_law(
    tiny_dataset: Path, tiny_preset: Path, other_skin: Path, tmp_path: Path
) -> None:
    run = tmp_path / "fused"
    argv = [str(tiny_dataset), "--out", str(run), "--preset", str(tiny_preset), "--folds", "2"]
    assert main([*argv, "--modality", "fused", "--task", "multi", "--threads", "1"]) == 0
    parent_ckpt = run / "fused-multi" / "model.ckpt"
    assert _finetune(other_skin, tmp_path / "ft", parent_ckpt, tiny_preset, "--epochs", "1") == 0
    info, _ = read_info(tmp_path / "ft" / "fused-multi" / "model.ckpt")
    assert info.config.fusion == "late" and info.config.skin_adapter
    parent_model, _ = load_checkpoint(parent_ckpt)
    model, _ = load_checkpoint(tmp_path / "ft" / "fused-multi" / "model.ckpt")
    before, after = parent_model.state_dict(), model.state_dict()
    assert model.skin_adapter is not None and model.skin_adapter.matrix().abs().sum() > 0
    assert torch.equal(before["tactile_reg.weight"], after["tactile_reg.weight"])
    assert torch.equal(before["touch_cls.weight"], after["touch_cls.weight"])
    assert not torch.equal(before["backbone.conv1.weight"], after["backbone.conv1.weight"])
