"""The image window (``Preset.image_window_px``): its geometry, the same crop at training and at
serving, and checkpoints that carry it (or, from before it, do not)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from labeling.contract import fit_image
from replay.estimator import _check_info
from schemas.errors import CheckpointError, ConfigError
from tests.support.training import draw_frame, write_dataset
from tests.training.tiny import tiny_preset, tiny_spec
from training.checkpoint import ModelInfo, load_checkpoint, save_checkpoint
from training.data import LoadedDataset, load_dataset
from training.ddp import DistContext
from training.inference import model_image, predict_batch
from training.loader import PairSet
from training.model import BACKBONES, ModelConfig, backbone, build_model, resnet34
from training.preprocess import (
    check_image_window,
    prepare_image,
    random_crop_image,
    window_px_for,
)
from training.presets import cpu, paper
from training.train import FitSpec, fit, make_info

WINDOW = (5, 3, 12, 18)
"""x, y, width, height in a 24 x 24 stored image: taller than wide, off centre."""


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> LoadedDataset:
    return load_dataset(
        write_dataset(
            tmp_path_factory.mktemp("win") / "ds", n_trials=3, pairs_per_trial=3, image_size=24
        )
    )


def _rgb(jpeg: bytes) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert bgr is not None
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def test_the_window_is_cut_from_the_stored_image_at_its_resolution(data: LoadedDataset) -> None:
    jpeg = data.pairs.image_jpeg[0]
    out = prepare_image(jpeg, input_size=16, stored_size=(24, 24), window_px=WINDOW)
    x, y, w, h = WINDOW
    assert out.shape == (3, h, w)
    expected = _rgb(jpeg)[y : y + h, x : x + w].transpose(2, 0, 1)
    assert torch.equal(out, torch.from_numpy(np.ascontiguousarray(expected)))


def test_the_evaluation_window_is_the_training_crop_at_the_centre_of_its_shifts(
    data: LoadedDataset,
) -> None:
    jpeg = data.pairs.image_jpeg[1]
    centre = prepare_image(jpeg, input_size=16, stored_size=(24, 24), window_px=WINDOW)
    kw = {"input_size": 16, "stored_size": (24, 24), "window_px": WINDOW, "shift": 4}
    assert torch.equal(centre, random_crop_image(jpeg, top=4, left=4, **kw))  # type: ignore[arg-type]
    # moved 3 px up and 4 px right: the rows above the window, the columns right of it
    moved = random_crop_image(jpeg, top=1, left=8, **kw)  # type: ignore[arg-type]
    x, y, w, h = WINDOW
    expected = _rgb(jpeg)[y - 3 : y - 3 + h, x + 4 : x + 4 + w].transpose(2, 0, 1)
    assert torch.equal(moved, torch.from_numpy(np.ascontiguousarray(expected)))
    # beyond the image the edge pixels repeat (the window at the top edge, shifted up)
    edge = random_crop_image(
        jpeg, input_size=16, stored_size=(24, 24), window_px=(0, 0, 8, 8), shift=2, top=0, left=2
    )
    assert torch.equal(edge[:, 0], edge[:, 2]) and edge.shape == (3, 8, 8)
    with pytest.raises(ValueError, match="outside"):
        random_crop_image(jpeg, top=9, left=0, **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "window", [(0, 0, 25, 8), (20, 0, 8, 8), (0, -1, 8, 8), (0, 0, 4, 8), (1, 2, 3)]
)
def test_a_window_outside_the_stored_image_is_refused(window: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match="image window"):
        check_image_window(window, (24, 24))


def test_a_presets_window_is_fractions_of_the_stored_image() -> None:
    window, shift = (0.3125, 0.125, 0.375, 0.625), 0.03125
    assert window_px_for(window, (256, 256), shift) == ([80, 32, 96, 160], 8)
    # another stored size: the same part of the image
    assert window_px_for(window, (128, 128), shift) == ([40, 16, 48, 80], 4)
    with pytest.raises(ConfigError, match="image_window"):
        replace(paper(), image_window=(0.5, 0.0, 0.6, 0.5))
    p = cpu()  # the cup's column from above the rim to below the base, 8 px shifts
    assert p.image_window is not None and p.backbone == "resnet10-w32"
    assert window_px_for(p.image_window, (256, 256), p.window_shift) == ([80, 32, 96, 160], 8)


def test_a_raw_camera_frame_is_cut_to_the_region_fitted_then_windowed() -> None:
    frame = draw_frame(70.0, 150.0, 64, np.random.default_rng(3))
    roi = [8, 4, 40, 56]
    direct = prepare_image(frame, input_size=16, stored_size=(24, 24), roi_px=roi, window_px=WINDOW)
    stored = cv2.cvtColor(
        fit_image(frame, size=(24, 24), fit="squash", roi_px=roi), cv2.COLOR_BGR2RGB
    )
    x, y, w, h = WINDOW
    expected = stored[y : y + h, x : x + w].transpose(2, 0, 1)
    assert torch.equal(direct, torch.from_numpy(np.ascontiguousarray(expected)))


def test_the_paper_keeps_resnet34_and_the_whole_image() -> None:
    p = paper()
    assert (p.backbone, p.image_window, p.input_size) == ("resnet34", None, 224)
    # the same parameter names and shapes as torchvision's resnet34 (an ImageNet state dict
    # loads), and the same first random draws as before the backbone was a choice
    torch.manual_seed(0)
    a = resnet34(num_classes=None)
    torch.manual_seed(0)
    b = backbone("resnet34")
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb) and all(torch.equal(sa[k], sb[k]) for k in sa)
    assert sum(p.numel() for p in a.parameters()) == 21_284_672
    assert set(BACKBONES) >= {"resnet34", "resnet10-w32"}


def test_the_small_backbone_keeps_the_names_and_reads_a_tall_window() -> None:
    small, big = backbone("resnet10-w32"), resnet34(num_classes=None)
    assert set(small.state_dict()) <= set(big.state_dict())
    assert small.features == 256
    net = build_model(ModelConfig("vision", "multi", 15, backbone="resnet10-w32")).eval()
    out = net(torch.randn(2, 3, 18, 12), None)
    assert out["volume"].shape == (2,) and out["logits"].shape == (2, 15)
    with pytest.raises(ValueError, match="backbone"):
        ModelConfig("vision", "multi", 15, backbone="resnet50")


def _window_spec(data: LoadedDataset, modality: str = "vision") -> FitSpec:
    # WINDOW in a 24 x 24 image, shifted by up to 2 px when training
    preset = tiny_preset(
        backbone="resnet10-w32",
        image_window=(5 / 24, 3 / 24, 12 / 24, 18 / 24),
        window_shift=2 / 24,
        epochs=1,
    )
    spec = tiny_spec(data, modality, "multi", preset=preset)
    return replace(spec, config=replace(spec.config, backbone="resnet10-w32"))


def test_a_window_model_trains_and_serves_through_the_same_crop(
    data: LoadedDataset, tmp_path: Path
) -> None:
    spec = _window_spec(data)
    rows = np.arange(len(data.pairs))
    model, info, _ = fit(data, rows, None, spec=spec, label="w", ctx=DistContext())
    assert info.image_window_px == list(WINDOW) and info.input_hw == (18, 12)
    # the evaluation loader's images are the serving path's images
    loader_image = PairSet(
        data.pairs,
        rows[:1],
        input_size=16,
        stored_size=(24, 24),
        with_images=True,
        window_px=info.image_window_px,
    )[0][0]
    assert torch.equal(loader_image, model_image(data.pairs.image_jpeg[0], info))
    path = tmp_path / "w.ckpt"
    saved = save_checkpoint(path, model, info)
    loaded, got = load_checkpoint(path)
    assert got == saved and got.config.backbone == "resnet10-w32"
    images = list(data.pairs.image_jpeg[:3])
    a = predict_batch(model, info, images, None)[0]
    b = predict_batch(loaded, got, images, None)[0]
    assert np.array_equal(a, b)


def test_a_checkpoint_from_before_the_window_loads_as_the_whole_image(
    data: LoadedDataset,
) -> None:
    spec = tiny_spec(data, "vision", "multi")
    info = make_info(data, np.arange(len(data.pairs)), spec)
    raw = json.loads(json.dumps(info.to_dict()))
    del raw["image_window_px"]
    old = ModelInfo.from_dict(raw)
    assert old.image_window_px is None and old.input_hw == (16, 16)
    assert model_image(data.pairs.image_jpeg[0], old).shape == (3, 16, 16)
    raw["image_window_px"] = [20, 0, 8, 8]
    with pytest.raises(ValueError, match="image window"):
        ModelInfo.from_dict(raw)


def test_an_estimator_refuses_a_checkpoint_whose_window_leaves_the_stored_image(
    data: LoadedDataset, tmp_path: Path
) -> None:
    spec = _window_spec(data)
    info = make_info(data, np.arange(len(data.pairs)), spec)
    _check_info(tmp_path / "ok.ckpt", info)
    with pytest.raises(CheckpointError, match="image window"):
        _check_info(tmp_path / "bad.ckpt", replace(info, image_window_px=[20, 0, 8, 8]))
