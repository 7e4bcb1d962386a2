"""The second-order tactile branch: its ridge start, fused models starting from the touch law,
the grip-force input through the serving path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from training.checkpoint import ModelInfo
from training.inference import predict, predict_batch
from training.model import ModelConfig, Poly2, build_model
from training.preprocess import IMAGE_MEAN, IMAGE_STD, tactile_input


def _law_data(n: int = 400, d: int = 28, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, d))
    y = 0.3 + 0.05 * z[:, 0] - 0.04 * z[:, 3] * z[:, d - 1] + 0.02 * z[:, 5] ** 2
    return torch.tensor(z, dtype=torch.float32), torch.tensor(y, dtype=torch.float64)


def test_poly2_expansion_has_every_square_and_product_once() -> None:
    poly = Poly2(3)
    z = torch.tensor([[1.0, 2.0, 3.0]])
    assert poly.expand(z).tolist() == [[1, 2, 3, 1, 2, 3, 4, 6, 9]]
    assert poly.n_out == 9


def test_warm_start_recovers_a_quadratic_law() -> None:
    z, y = _law_data()
    model = build_model(
        ModelConfig("tactile", "reg", 15, tactile_branch="poly2", tactile_inputs=28)
    )
    model.warm_start(z, y, alpha=1e-6)
    with torch.no_grad():
        pred = model(None, z)["volume"].double()
    assert float((pred - y).abs().max()) < 1e-3


def test_a_fused_model_starts_from_the_touch_law() -> None:
    z, y = _law_data(n=64)
    torch.manual_seed(0)
    fused = build_model(
        ModelConfig("fused", "multi", 15, tactile_branch="poly2", tactile_inputs=28)
    )
    touch = build_model(
        ModelConfig("tactile", "reg", 15, tactile_branch="poly2", tactile_inputs=28)
    )
    fused.warm_start(z, y, alpha=1.0)
    touch.warm_start(z, y, alpha=1.0)
    fused.eval()
    with torch.no_grad():
        images = torch.randn(4, 3, 32, 32)
        assert torch.allclose(fused(images, z[:4])["volume"], touch(None, z[:4])["volume"])


def test_an_fc_branch_ignores_the_warm_start() -> None:
    z, y = _law_data(n=32, d=27)
    model = build_model(ModelConfig("tactile", "reg", 15))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    model.warm_start(z, y, alpha=1.0)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_the_grip_force_is_appended_as_the_28th_value() -> None:
    values = np.ones((2, 27), np.float32)
    out = tactile_input(values, np.zeros(27, np.float32), "tared", grip_force_n=np.array([3, 4]))
    assert out.shape == (2, 28) and out[:, -1].tolist() == [3, 4]
    with pytest.raises(ValueError, match="not finite"):
        tactile_input(values, None, "raw", grip_force_n=np.array([np.nan, 1.0]))


def _grip_model() -> tuple[torch.nn.Module, ModelInfo]:
    config = ModelConfig("tactile", "multi", 15, tactile_branch="poly2", tactile_inputs=28)
    model = build_model(config)
    z, y = _law_data()
    model.warm_start(z, y, alpha=1.0)
    info = ModelInfo(
        config=config,
        variant="tactile-multi",
        input_size=32,
        resize_size=37,
        stored_size=(48, 48),
        image_fit="squash",
        tactile_mean=[0.0] * 28,
        tactile_std=[1.0] * 28,
        bin_width_ml=10.0,
        max_volume_ml=150.0,
        label_rule="",
        image_mean=IMAGE_MEAN,
        image_std=IMAGE_STD,
        tactile_input="tared",
    )
    return model.eval(), info


def test_a_grip_model_reads_the_force_through_predict() -> None:
    model, info = _grip_model()
    values = np.zeros((3, 27), np.float32)
    base = np.zeros(27, np.float32)
    low, _ = predict_batch(model, info, None, values, baseline_ut=base, grip_force_n=[1, 1, 1])
    high, _ = predict_batch(model, info, None, values, baseline_ut=base, grip_force_n=[3, 3, 3])
    assert not np.allclose(low, high)  # the force changes the estimate
    one, _ = predict(model, info, None, values[0], baseline_ut=base, grip_force_n=3.0)
    assert one == pytest.approx(high[0], abs=1e-4)


def test_a_grip_model_without_the_force_is_refused() -> None:
    model, info = _grip_model()
    with pytest.raises(ValueError, match="measured force"):
        predict(model, info, None, np.zeros(27, np.float32), baseline_ut=np.zeros(27))


def test_photometric_jitter_scales_each_channel_and_clips() -> None:
    from training.preprocess import jitter_image

    image = torch.full((3, 4, 4), 200, dtype=torch.uint8)
    out = jitter_image(image, np.array([0.5, 1.0, 1.5]))
    assert out.dtype == torch.uint8
    assert out[0].unique().tolist() == [100]
    assert out[1].unique().tolist() == [200]
    assert out[2].unique().tolist() == [255]  # clipped


def test_a_preset_file_with_an_impossible_jitter_is_refused(tmp_path: Path) -> None:
    from schemas.errors import ConfigError
    from training.presets import preset_from_toml

    path = tmp_path / "bad.toml"
    path.write_text('base = "cpu"\nphotometric_jitter = 1.5\n')
    with pytest.raises(ConfigError, match="photometric_jitter"):
        preset_from_toml(path)


def test_centre_training_crops_are_the_evaluation_crop_and_keep_the_plan() -> None:
    from training.preprocess import prepare_image, random_crop_image
    from training.train import crop_offsets

    rand = crop_offsets(np.random.default_rng(3), 50, 9, "random")
    centre_rng = np.random.default_rng(3)
    centre = crop_offsets(centre_rng, 50, 9, "centre")
    assert rand.min() >= 0 and rand.max() <= 9 and len(np.unique(rand)) > 1
    assert (centre == 4).all()
    # the generator moved on as far as with random crops: later draws do not change
    same = np.random.default_rng(3)
    same.integers(0, 10, size=(50, 2))
    assert centre_rng.random() == same.random()
    # and a centre offset is what evaluation crops
    img = np.random.default_rng(0).integers(0, 255, size=(80, 80, 3), dtype=np.uint8)
    kw = {"input_size": 64, "stored_size": (80, 80), "image_fit": "squash"}
    assert (random_crop_image(img, top=4, left=4, **kw) == prepare_image(img, **kw)).all()


def test_padded_training_crops_shift_farther_and_keep_the_evaluation_crop_at_their_centre() -> None:
    from training.preprocess import prepare_image, random_crop_image

    img = np.random.default_rng(1).integers(0, 255, size=(80, 80, 3), dtype=np.uint8)
    kw = {"input_size": 64, "stored_size": (80, 80), "image_fit": "squash"}
    centre = prepare_image(img, **kw)  # resized to 73, cropped at 4
    assert (random_crop_image(img, top=4 + 8, left=4 + 8, pad=8, **kw) == centre).all()
    # 8 px beyond the unpadded range: the edge row and column repeated, the rest shifted
    far = random_crop_image(img, top=0, left=0, pad=8, **kw)
    inner = random_crop_image(img, top=0, left=0, **kw)
    assert (far[:, 8:, 8:] == inner[:, :56, :56]).all()
    assert (far[:, :8, 8] == inner[:, :1, 0]).all()
    with pytest.raises(ValueError, match="outside"):
        random_crop_image(img, top=9 + 16 + 1, left=0, pad=8, **kw)
