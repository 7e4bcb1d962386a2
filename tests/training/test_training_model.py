"""The network: torchvision-compatible ResNet-34 naming and ImageNet weights (the shapes of
every variant are checked where each is trained, in test_training_loop.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from schemas.errors import CheckpointError
from training.model import ModelConfig, build_model, load_pretrained, resnet34
from training.tensorfile import write_tensor_file


def _bn(prefix: str, c: int) -> list[tuple[str, tuple[int, ...]]]:
    return [
        (f"{prefix}.weight", (c,)),
        (f"{prefix}.bias", (c,)),
        (f"{prefix}.running_mean", (c,)),
        (f"{prefix}.running_var", (c,)),
        (f"{prefix}.num_batches_tracked", ()),
    ]


def torchvision_resnet34_keys() -> list[tuple[str, tuple[int, ...]]]:
    """torchvision.models.resnet34's state dict names and shapes, from its architecture:
    BasicBlocks [3, 4, 6, 3] at widths 64, 128, 256, 512; a 1x1 conv + BN downsample where
    the stride or width changes; fc 512 -> 1000."""
    keys: list[tuple[str, tuple[int, ...]]] = [("conv1.weight", (64, 3, 7, 7)), *_bn("bn1", 64)]
    inplanes = 64
    for layer, (blocks, planes) in enumerate(
        zip((3, 4, 6, 3), (64, 128, 256, 512), strict=True), 1
    ):
        for b in range(blocks):
            p = f"layer{layer}.{b}"
            cin = inplanes if b == 0 else planes
            keys += [(f"{p}.conv1.weight", (planes, cin, 3, 3)), *_bn(f"{p}.bn1", planes)]
            keys += [(f"{p}.conv2.weight", (planes, planes, 3, 3)), *_bn(f"{p}.bn2", planes)]
            if b == 0 and (layer > 1):
                keys += [
                    (f"{p}.downsample.0.weight", (planes, cin, 1, 1)),
                    *_bn(f"{p}.downsample.1", planes),
                ]
        inplanes = planes
    keys += [("fc.weight", (1000, 512)), ("fc.bias", (1000,))]
    return keys


def test_resnet34_has_torchvisions_names_and_shapes() -> None:
    ours = [(k, tuple(v.shape)) for k, v in resnet34().state_dict().items()]
    assert sorted(ours) == sorted(torchvision_resnet34_keys())
    assert (
        sum(
            v.numel()
            for k, v in resnet34().state_dict().items()
            if "running" not in k and "num_batches" not in k
        )
        == 21_797_672
    )


def test_resnet34_computes_what_torchvisions_does_where_it_imports() -> None:
    """Where torchvision imports (a CUDA build of torch; not the pinned CPU build, against which
    its wheel's extension cannot load), its resnet34 holding our weights gives our outputs."""
    try:
        from torchvision.models import resnet34 as tv_resnet34
    except Exception as exc:  # absent, or present and failing to load its extension
        pytest.skip(f"torchvision does not import here ({type(exc).__name__})")
    ours = resnet34().eval()
    theirs = tv_resnet34(weights=None).eval()
    theirs.load_state_dict(ours.state_dict(), strict=True)
    x = torch.randn(2, 3, 64, 64, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        torch.testing.assert_close(theirs(x), ours(x))


def _imagenet_like_state() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    return {
        k: (
            torch.randint(0, 100, shape, generator=g)
            if k.endswith("num_batches_tracked")
            else torch.randn(shape, generator=g)
        )
        for k, shape in torchvision_resnet34_keys()
    }


@pytest.mark.parametrize("suffix", [".pth", ".safetensors"])
def test_pretrained_torchvision_state_dict_loads_into_the_image_branch(
    tmp_path: Path, suffix: str
) -> None:
    state = _imagenet_like_state()
    path = tmp_path / f"resnet34{suffix}"
    if suffix == ".pth":
        torch.save(state, path)
    else:
        write_tensor_file(path, state, {})
    model = build_model(ModelConfig("fused", "multi", 15))
    head_before = model.reg_head.weight.clone()  # type: ignore[union-attr]
    assert load_pretrained(model, path) == len(state) - 2  # fc dropped
    assert model.backbone is not None
    loaded = model.backbone.state_dict()
    for k, v in state.items():
        if not k.startswith("fc."):
            assert torch.equal(loaded[k], v), k
    assert torch.equal(model.reg_head.weight, head_before)  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="needs tactile"):
        model(torch.randn(2, 3, 32, 32), None)


def test_pretrained_with_a_wrong_shape_or_missing_key_is_refused(tmp_path: Path) -> None:
    model = build_model(ModelConfig("vision", "reg", 15))
    state = _imagenet_like_state()
    state["layer3.0.conv1.weight"] = torch.zeros(256, 128, 5, 5)
    torch.save(state, tmp_path / "bad.pth")
    with pytest.raises(CheckpointError, match="wrong shape"):
        load_pretrained(model, tmp_path / "bad.pth")
    state["layer3.0.conv1.weight"] = torch.zeros(256, 128, 3, 3)
    state["module.extra"] = torch.zeros(1)
    torch.save(state, tmp_path / "extra.pth")
    with pytest.raises(CheckpointError, match="1 unexpected"):
        load_pretrained(model, tmp_path / "extra.pth")
    del state["layer3.0.conv1.weight"], state["module.extra"]
    torch.save(state, tmp_path / "missing.pth")
    with pytest.raises(CheckpointError, match="1 keys missing"):
        load_pretrained(model, tmp_path / "missing.pth")
    with pytest.raises(CheckpointError, match="no image branch"):
        load_pretrained(build_model(ModelConfig("tactile", "reg", 15)), tmp_path / "missing.pth")


def test_late_fusion_serves_the_weighed_mix_of_each_branchs_own_heads() -> None:
    cfg = ModelConfig(
        "fused", "multi", 15, tactile_branch="poly2", tactile_inputs=28, fusion="late"
    )
    model = build_model(cfg).eval()
    names = set(model.state_dict())
    assert "fusion_weight" in names and "backbone.layer4.2.conv2.weight" in names
    assert {"cls_head.weight", "touch_cls.weight", "reg_head.weight", "tactile_reg.weight"} <= names
    assert model.cls_head is not None and model.cls_head.in_features == cfg.image_features
    image, tactile = torch.randn(3, 3, 32, 32), torch.randn(3, 28)
    model.fusion_weight.fill_(0.25)
    with torch.no_grad():
        out = model(image, tactile)
        # each head reads its own branch only: a new image leaves the touch heads as they were
        other = model(torch.randn(3, 3, 32, 32), tactile)
    torch.testing.assert_close(other["volume_touch"], out["volume_touch"])
    torch.testing.assert_close(other["logits_touch"], out["logits_touch"])
    assert not torch.allclose(other["volume_image"], out["volume_image"])
    mix = 0.75 * out["volume_touch"] + 0.25 * out["volume_image"]
    torch.testing.assert_close(out["volume"], mix)
    probs = 0.75 * out["logits_touch"].log_softmax(1) + 0.25 * out["logits_image"].log_softmax(1)
    torch.testing.assert_close(out["logits"], probs)
    # the fc tactile branch gets a volume head of its own
    fc = build_model(ModelConfig("fused", "reg", 15, fusion="late"))
    assert fc.touch_head is not None and fc.reg_head is not None
    assert fc.reg_head.in_features == cfg.image_features


@pytest.mark.parametrize(
    ("modality", "task"), [("tactile", "multi"), ("vision", "reg"), ("fused", "cls")]
)
def test_late_fusion_needs_two_regression_heads(modality: str, task: str) -> None:
    with pytest.raises(ValueError, match="late fusion combines two regression heads"):
        ModelConfig(modality, task, 15, fusion="late")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="fusion 'early'"):
        ModelConfig("fused", "multi", 15, fusion="early")  # type: ignore[arg-type]
