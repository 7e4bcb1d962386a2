"""fusion = "separate": a late-fused model made of a vision-only and a tactile-only model."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from training.calibration import N_CALIBRATION, calibration_images
from training.checkpoint import ModelInfo, load_calibrated, load_checkpoint, save_checkpoint
from training.cli import main
from training.compose import compose_late
from training.data import load_dataset
from training.held_out import HeldOut, late_fusion_weight
from training.model import ModelConfig, build_model
from training.runtimes import fresh_model


def _part(
    modality: str, branch: str, seed: int, backbone: str = "resnet34"
) -> tuple[torch.nn.Module, ModelInfo]:
    torch.manual_seed(seed)
    cfg = ModelConfig(
        modality,  # type: ignore[arg-type]
        "multi",
        15,
        tactile_branch=branch,  # type: ignore[arg-type]
        tactile_inputs=28,
        backbone=backbone if modality == "vision" else "resnet34",
    )
    model = build_model(cfg).eval()
    if model.tactile_poly is not None:  # statistics a trained model would have
        model.tactile_poly.fit(torch.randn(64, 28))
    _, info = fresh_model(32)
    window = [2, 0, 24, 32] if backbone != "resnet34" and modality == "vision" else None
    return model, replace(info, config=cfg, variant=f"{modality}-multi", image_window_px=window)


@pytest.mark.parametrize(
    ("branch", "backbone"), [("poly2", "resnet34"), ("fc", "resnet34"), ("poly2", "resnet10-w32")]
)
def test_the_composed_model_serves_each_parts_own_outputs_and_their_mix(
    branch: str, backbone: str
) -> None:
    vision = _part("vision", branch, 1, backbone)
    tactile = _part("tactile", branch, 2)
    model, info = compose_late(vision, tactile, weight=0.2, variant="fused-multi")  # type: ignore[arg-type]
    assert info.config.modality == "fused" and info.config.fusion == "late"
    assert info.variant == "fused-multi" and info.input_size == vision[1].input_size
    # the image branch and its geometry are the vision model's
    assert info.config.backbone == backbone
    assert info.image_window_px == vision[1].image_window_px
    image, touch = torch.randn(4, 3, *info.input_hw), torch.randn(4, 28)
    with torch.no_grad():
        out = model(image, touch)
        v, t = vision[0](image, None), tactile[0](None, touch)
    torch.testing.assert_close(out["volume_image"], v["volume"])  # the vision model, unchanged
    torch.testing.assert_close(out["volume_touch"], t["volume"])  # the tactile model, unchanged
    torch.testing.assert_close(out["logits_image"], v["logits"])
    torch.testing.assert_close(out["logits_touch"], t["logits"])
    torch.testing.assert_close(out["volume"], 0.8 * t["volume"] + 0.2 * v["volume"])


def test_parts_that_do_not_fit_together_are_refused() -> None:
    vision, tactile = _part("vision", "poly2", 1), _part("tactile", "poly2", 2)
    with pytest.raises(ValueError, match="need a vision and a tactile model"):
        compose_late(tactile, vision, weight=0.1, variant="x")  # type: ignore[arg-type]
    other = (tactile[0], replace(tactile[1], bin_width_ml=5.0))
    with pytest.raises(ValueError, match="differ in bin_width_ml"):
        compose_late(vision, other, weight=0.1, variant="x")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"image weight 1\.5"):
        compose_late(vision, tactile, weight=1.5, variant="x")  # type: ignore[arg-type]


@pytest.mark.slow
def test_a_separate_fused_run_is_made_of_its_own_vision_and_tactile_rows(
    tiny_dataset: Path, tiny_preset: Path, tmp_path: Path
) -> None:
    """``--modality fused`` under ``fusion = "separate"`` trains the vision-only and
    tactile-only models of each task as their own rows, and the fused rows are their held-out
    volumes mixed at the weight of the other folds; the all-data checkpoint is the two all-data
    models composed."""
    preset = tmp_path / "separate.toml"
    preset.write_text(tiny_preset.read_text() + 'fusion = "separate"\n', encoding="utf-8")
    run = tmp_path / "run"
    argv = [str(tiny_dataset), "--out", str(run), "--preset", str(preset), "--folds", "2"]
    assert main([*argv, "--modality", "fused", "--task", "multi", "--seed", "5"]) == 0
    table = json.loads((run / "metrics.json").read_text())
    assert set(table["intervals"]) >= {"vision-multi", "tactile-multi", "fused-multi"}
    parts = {
        m: [HeldOut.load(run / f"{m}-multi" / f"fold{k}" / "predictions.npz") for k in (0, 1)]
        for m in ("vision", "tactile", "fused")
    }
    for k in (0, 1):
        v, t, f, other_v, other_t = (
            parts["vision"][k], parts["tactile"][k], parts["fused"][k],
            parts["vision"][1 - k], parts["tactile"][1 - k],
        )  # fmt: skip
        w = late_fusion_weight(other_t.pred_ml - other_t.true_ml, other_v.pred_ml - other_v.true_ml)
        assert f.fusion_weight == pytest.approx(w)
        np.testing.assert_array_equal(f.rows, t.rows)
        np.testing.assert_allclose(
            f.pred_ml, np.clip(t.pred_ml + w * (v.pred_ml - t.pred_ml), 0, 150)
        )
        record = json.loads((run / "fused-multi" / f"fold{k}" / "metrics.json").read_text())
        assert record["parts"] == ["vision-multi", "tactile-multi"]
        assert record["metrics"]["mae_ml"] == pytest.approx(np.abs(f.pred_ml - f.true_ml).mean())
    assert "made of the vision and tactile rows" in (run / "table.md").read_text()
    fused, info, f_images = load_calibrated(run / "fused-multi" / "model.ckpt")
    vision, v_info, v_images = load_calibrated(run / "vision-multi" / "model.ckpt")
    tactile, t_info, t_images = load_calibrated(run / "tactile-multi" / "model.ckpt")
    # the all-data image model carries its training frames as the network sees them, evenly
    # spaced over the rows; the composed model its vision part's, a tactile model none
    data = load_dataset(tiny_dataset)
    expected = calibration_images(data, np.arange(len(data.pairs)), v_info)
    assert expected is not None and expected.shape[0] == min(N_CALIBRATION, len(data.pairs))
    assert v_images is not None and torch.equal(v_images, expected)
    assert f_images is not None and torch.equal(f_images, expected)
    assert t_images is None
    overall = table["fusion_weights"]["fused-multi"]["all_folds"]
    assert float(fused.fusion_weight) == pytest.approx(overall, abs=1e-6)
    assert info.interval_ml is not None and info.tactile_mean == t_info.tactile_mean
    image, touch = torch.randn(2, 3, 16, 16), torch.randn(2, info.config.tactile_inputs)
    with torch.no_grad():
        out = fused(image, touch)
        torch.testing.assert_close(out["volume_image"], vision(image, None)["volume"])
        torch.testing.assert_close(out["volume_touch"], tactile(None, touch)["volume"])
    # a run whose checkpoints were saved without calibration images (an earlier vt-train):
    # running its command again adds them, the weights and model ids as they were
    for name in ("vision-multi", "fused-multi"):
        path = run / name / "model.ckpt"
        model, old = load_checkpoint(path)
        save_checkpoint(path, model, old)
        assert load_calibrated(path)[2] is None
    # resuming the finished run composes the same rows again
    assert main([*argv, "--modality", "fused", "--task", "multi", "--seed", "5"]) == 0
    for name, before in (("vision-multi", v_info), ("fused-multi", info)):
        _, after, images = load_calibrated(run / name / "model.ckpt")
        assert after.model_id == before.model_id
        assert images is not None and torch.equal(images, expected)
    assert (
        json.loads((run / "metrics.json").read_text())["fusion_weights"] == table["fusion_weights"]
    )
