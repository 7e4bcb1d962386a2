"""The visuo-tactile network: a ResNet-34 image branch and a fully-connected tactile branch.

Following Zhu et al., the image branch is ResNet-34 up to its global average pool (512 features)
followed by a fully-connected layer of 512 units; the tactile branch maps the 27 normalised flux
values through a fully-connected layer of 27 units. The branches are concatenated and feed a
classification head (one logit per 10 ml bin) and a regression head (volume / max volume).
A ``late``-fused model (ours, :attr:`ModelConfig.fusion`) gives each branch its own heads and
weighs their outputs by their held-out errors instead. Vision-only and tactile-only variants
drop the other branch; single-task variants drop the other head.

The ResNet is written here with parameter names identical to ``torchvision.models.resnet34``,
so an ImageNet state dict in torchvision's naming loads into :attr:`VisuoTactileNet.backbone`
unchanged (see :func:`load_pretrained`). The layout follows torchvision's ``resnet.py``: tiny
helpers, the block, the network, a builder. torchvision itself is no dependency: the wheel built
for torch 2.13 (0.28) links torch's CUDA libraries and does not import on the CPU build pinned
here, and its ``resnet34`` is this same network (same parameters, same cost; docs/training.md).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Final

import torch
from torch import Tensor, nn

from schemas.errors import CheckpointError
from schemas.tactile import N_CHANNELS
from training.tensorfile import read_tensor_file  # the one safe reader for weight files
from training.variants import (  # re-exported: replay and the vt-train CLI name them from here
    FUSIONS,
    MODALITIES,
    TACTILE_BRANCHES,
    TASKS,
    Fusion,
    Modality,
    TactileBranch,
    Task,
)

RESNET34_LAYERS: Final = (3, 4, 6, 3)
RESNET_FEATURES: Final = 512

#: Image backbones by name: blocks per stage and the first stage's width (the stages double
#: it). ``resnet34`` is the paper's (torchvision's, names and shapes); ``resnet10-w32`` one
#: block per stage at half the width, sized for the ``cpu`` preset's 2 cores (1/15 of
#: ResNet-34's multiply-adds per pixel, 1.2 M parameters; docs/training.md, "The image branch").
BACKBONES: Final[dict[str, tuple[tuple[int, ...], int]]] = {
    "resnet34": (RESNET34_LAYERS, 64),
    "resnet10-w32": ((1, 1, 1, 1), 32),
}


# -- ResNet-34 (torchvision naming) ------------------------------------------------------------


def _conv3x3(in_planes: int, out_planes: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_planes, out_planes, kernel_size=3, stride=stride, padding=1, bias=False)


def _conv1x1(in_planes: int, out_planes: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_planes, out_planes, kernel_size=1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection (He et al. 2016, fig. 2)."""

    expansion: int = 1

    def __init__(
        self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None
    ) -> None:
        super().__init__()
        self.conv1 = _conv3x3(inplanes, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """torchvision's ResNet with BasicBlocks; ``num_classes=None`` ends at the pool
    (``8 * width`` features: 512 at torchvision's ``width`` 64). Another ``width`` scales every
    stage and keeps the parameter names."""

    def __init__(
        self, layers: tuple[int, ...], *, num_classes: int | None = 1000, width: int = 64
    ) -> None:
        super().__init__()
        self.inplanes = width
        self.features = 8 * width
        self.conv1 = nn.Conv2d(3, self.inplanes, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(self.inplanes)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_layer(width, layers[0])
        self.layer2 = self._make_layer(2 * width, layers[1], stride=2)
        self.layer3 = self._make_layer(4 * width, layers[2], stride=2)
        self.layer4 = self._make_layer(8 * width, layers[3], stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(self.features, num_classes) if num_classes is not None else None
        # torchvision's initialisation, so from-scratch training starts where theirs does
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)

    def _make_layer(self, planes: int, blocks: int, stride: int = 1) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes:
            downsample = nn.Sequential(
                _conv1x1(self.inplanes, planes, stride), nn.BatchNorm2d(planes)
            )
        layers: list[nn.Module] = [BasicBlock(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes
        layers += [BasicBlock(planes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        x = torch.flatten(self.avgpool(x), 1)
        return x if self.fc is None else self.fc(x)


def resnet34(*, num_classes: int | None = 1000) -> ResNet:
    """ResNet-34 with torchvision's parameter names; ``num_classes=None`` drops ``fc``."""
    return ResNet(RESNET34_LAYERS, num_classes=num_classes)


def backbone(name: str, *, num_classes: int | None = None) -> ResNet:
    """The image backbone :data:`BACKBONES` names (KeyError for another name)."""
    layers, width = BACKBONES[name]
    return ResNet(layers, num_classes=num_classes, width=width)


# -- the visuo-tactile network -----------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ModelConfig:
    """Everything needed to rebuild the network's structure (stored in every checkpoint)."""

    modality: Modality
    task: Task
    n_classes: int
    """One logit per 10 ml bin (the dataset manifest's ``n_classes``)."""
    image_features: int = RESNET_FEATURES
    """Units of the fully-connected layer after the ResNet pool (the paper: 512)."""
    tactile_features: int = N_CHANNELS
    """Units of the tactile fully-connected layer (the paper: 27); ``fc`` branch only."""
    backbone: str = "resnet34"
    """The image branch's ResNet (:data:`BACKBONES`): ``resnet34``, the paper's, or the
    ``cpu`` preset's ``resnet10-w32``."""
    tactile_branch: TactileBranch = "fc"
    """``fc``: the paper's fully-connected layer + ReLU. ``poly2``: the standardised inputs, their
    squares and pairwise products (a second-order expansion, no learned layer of its own); the
    heads are linear in it, and their tactile weights start at the least-squares solution
    (see :meth:`VisuoTactileNet.warm_start`)."""
    tactile_inputs: int = N_CHANNELS
    """Values the tactile branch reads: the 27 skin channels, plus the gripper's measured force
    when 28."""
    fusion: Fusion = "concat"
    """How a fused model's volume is made. ``concat``: the paper's, one regression head on the
    concatenated features (with ``poly2``: the touch law plus an image head started at zero).
    ``late``: each branch has its own regression head, trained on the volume as its
    single-modality model would be, and the volume is ``touch + w * (image - touch)`` with the
    weight ``w`` (the buffer ``fusion_weight``) chosen after training from held-out errors
    (:func:`training.held_out.late_fusion_weight`); each branch has its own class head too, and
    the classes are the same mix of their log-probabilities."""
    skin_adapter: bool = False
    """The tactile input passes through a :class:`SkinAdapter` first: the map a model fine-tuned
    to another skin unit (``vt-train --finetune``) learns from that skin's field to the one its
    parent was trained on."""

    def __post_init__(self) -> None:
        if self.modality not in MODALITIES:
            raise ValueError(f"modality {self.modality!r} not one of {MODALITIES}")
        if self.task not in TASKS:
            raise ValueError(f"task {self.task!r} not one of {TASKS}")
        if self.n_classes < 1:
            raise ValueError(f"n_classes must be >= 1, got {self.n_classes}")
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone {self.backbone!r} not one of {tuple(BACKBONES)}")
        if self.tactile_branch not in TACTILE_BRANCHES:
            raise ValueError(
                f"tactile branch {self.tactile_branch!r} not one of {TACTILE_BRANCHES}"
            )
        if self.tactile_inputs not in (N_CHANNELS, N_CHANNELS + 1):
            raise ValueError(f"tactile inputs {self.tactile_inputs}: expected 27 or 28")
        if self.fusion not in FUSIONS:
            raise ValueError(f"fusion {self.fusion!r} not one of {FUSIONS}")
        if self.fusion == "late" and not (self.modality == "fused" and self.has_reg):
            raise ValueError(
                f"late fusion combines two regression heads: a {self.modality}-{self.task} "
                "model has not both"
            )

    @property
    def uses_image(self) -> bool:
        return self.modality in ("vision", "fused")

    @property
    def uses_tactile(self) -> bool:
        return self.modality in ("tactile", "fused")

    @property
    def has_cls(self) -> bool:
        return self.task in ("cls", "multi")

    @property
    def has_reg(self) -> bool:
        return self.task in ("reg", "multi")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> ModelConfig:
        return cls(**raw)


_FIT_ROWS: Final = 4096
"""Rows expanded at a time when fitting a ``poly2`` branch's statistics and law."""


class Poly2(nn.Module):
    """The second-order expansion ``[z, z_i z_j for i <= j]`` of ``(B, d)`` inputs, each output
    column standardised with statistics of the training rows (buffers, set by :meth:`fit`).

    The skin's volume signal sits in small-variance, second-order directions of its channels
    (the shear of the liquid's weight under a grip that varies per grasp): a linear law in this
    expansion fits it, a small ReLU layer trained from scratch on a few dozen grasps does not
    (docs/training.md, "The tactile branch")."""

    index_i: Tensor
    index_j: Tensor
    mean: Tensor
    std: Tensor

    def __init__(self, n_in: int) -> None:
        super().__init__()
        i, j = torch.triu_indices(n_in, n_in)
        self.register_buffer("index_i", i, persistent=False)
        self.register_buffer("index_j", j, persistent=False)
        self.n_out = n_in + len(i)
        self.register_buffer("mean", torch.zeros(self.n_out))
        self.register_buffer("std", torch.ones(self.n_out))

    def expand(self, z: Tensor) -> Tensor:
        return torch.cat([z, z[:, self.index_i] * z[:, self.index_j]], dim=1)

    @torch.no_grad()
    def fit(self, z: Tensor) -> None:
        # two passes over chunks of rows, summed in float64: the expansion of every row at once
        # (434 columns for 28 inputs) would grow with the dataset
        parts = torch.split(z.float(), _FIT_ROWS)
        total = sum(self.expand(c).double().sum(dim=0) for c in parts)
        mean = torch.as_tensor(total) / len(z)
        sq = sum(((self.expand(c).double() - mean) ** 2).sum(dim=0) for c in parts)
        self.mean.copy_(mean.float())
        self.std.copy_((torch.as_tensor(sq) / len(z)).sqrt().float().clamp_min(1e-6))

    def forward(self, z: Tensor) -> Tensor:
        return (self.expand(z) - self.mean) / self.std


class SkinAdapter(nn.Module):
    """``z + z @ D.T + b`` on the normalised tactile input, ``D`` held block-diagonal: one 3x3
    block per taxel (its Bx, By, Bz), and a gain for the grip force when it is read.

    Another skin unit reads the same pad loads through other magnets: its patches sit, tilt and
    are magnetised a little differently, and its Hall elements are misaligned and scaled
    differently (rigs/sim/skin.py; docs/simulation.md, "Magnetic skin"). To first order in the
    patch's displacement each taxel's tared field is its own 3x3 Jacobian times that
    displacement, so one skin's field maps onto another's by a 3x3 map per taxel. Starts at the
    identity (``D = 0``, ``b = 0``): the parent model unchanged."""

    mask: Tensor

    def __init__(self, n_in: int) -> None:
        super().__init__()
        self.delta = nn.Parameter(torch.zeros(n_in, n_in))
        self.bias = nn.Parameter(torch.zeros(n_in))
        mask = torch.block_diag(*[torch.ones(3, 3)] * (N_CHANNELS // 3))
        if n_in > N_CHANNELS:
            mask = torch.block_diag(mask, torch.ones(n_in - N_CHANNELS, n_in - N_CHANNELS))
        self.register_buffer("mask", mask, persistent=False)

    def matrix(self) -> Tensor:
        """The map's ``D`` (zero off the blocks)."""
        return self.delta * self.mask

    def forward(self, z: Tensor) -> Tensor:
        return z + z @ self.matrix().T.to(z.dtype) + self.bias.to(z.dtype)


class VisuoTactileNet(nn.Module):
    """The paper's network; ``forward`` returns ``{"logits": (B, n_classes), "volume": (B,)}``.

    Inputs are already normalised (see :mod:`training.preprocess`): ``image`` is float
    ``(B, 3, H, W)``, ``tactile`` float ``(B, 27)``; a branch the modality does not use ignores
    its input (pass None). ``volume`` is the regression output in units of the label scheme's
    maximum volume (multiply by ``max_volume_ml`` for millilitres). A head the task lacks is
    absent from the output dict.
    """

    fusion_weight: Tensor

    def __init__(self, config: ModelConfig, *, initialise: bool = True) -> None:
        super().__init__()
        self.config = config
        late = config.fusion == "late"
        width = 0
        self.backbone: ResNet | None = None
        self.image_fc: nn.Linear | None = None
        self.tactile_fc: nn.Linear | None = None
        if config.uses_image:
            if initialise:
                self.backbone = backbone(config.backbone)
            else:  # shapes only (no memory, no random init): weights are assigned from a file
                with torch.device("meta"):
                    self.backbone = backbone(config.backbone)
            self.image_fc = nn.Linear(self.backbone.features, config.image_features)
            width += config.image_features
        self.skin_adapter: SkinAdapter | None = None
        if config.uses_tactile and config.skin_adapter:
            self.skin_adapter = SkinAdapter(config.tactile_inputs)
        self.tactile_poly: Poly2 | None = None
        self.tactile_reg: nn.Linear | None = None
        self.touch_head: nn.Linear | None = None
        learned = width  # features from learned layers (the regression head reads these)
        if config.uses_tactile and config.tactile_branch == "poly2":
            self.tactile_poly = Poly2(config.tactile_inputs)
            width += self.tactile_poly.n_out
            if config.has_reg:
                # the touch law: linear in the expansion, started at the ridge solution
                self.tactile_reg = nn.Linear(self.tactile_poly.n_out, 1)
        elif config.uses_tactile:
            self.tactile_fc = nn.Linear(config.tactile_inputs, config.tactile_features)
            width += config.tactile_features
            if late:
                self.touch_head = nn.Linear(config.tactile_features, 1)
            else:
                learned = width
        self.relu = nn.ReLU(inplace=True)
        self.touch_cls: nn.Linear | None = None
        self.cls_head: nn.Linear | None = None
        if late and config.has_cls:
            # each branch classifies on its own features, as its single-modality model does
            self.cls_head = nn.Linear(config.image_features, config.n_classes)
            self.touch_cls = nn.Linear(width - config.image_features, config.n_classes)
        elif config.has_cls:
            self.cls_head = nn.Linear(width, config.n_classes)
        self.reg_head = nn.Linear(learned, 1) if config.has_reg and learned else None
        if late:
            # late fusion: reg_head is the image branch's own volume head; the weight of the
            # image estimate is set after training (0 until then: the touch estimate)
            self.register_buffer("fusion_weight", torch.zeros(1))
        elif self.reg_head is not None and self.tactile_reg is not None:
            # a fused model starts from the touch law; the image branch learns what it adds
            nn.init.zeros_(self.reg_head.weight)
            nn.init.zeros_(self.reg_head.bias)

    def forward(self, image: Tensor | None, tactile: Tensor | None) -> dict[str, Tensor]:
        parts: list[Tensor] = []
        poly: Tensor | None = None
        if self.backbone is not None and self.image_fc is not None:
            if image is None:
                raise ValueError(f"a {self.config.modality} model needs an image")
            parts.append(self.relu(self.image_fc(self.backbone(image))))
        if self.config.uses_tactile:
            if tactile is None:
                raise ValueError(f"a {self.config.modality} model needs tactile values")
            touch, poly = self._touch_features(tactile)
            parts.append(touch)
        # concatenation fusion; a single-branch model passes its features through
        features = parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)
        out: dict[str, Tensor] = {}
        if self.config.fusion == "late":
            return self._late(parts, poly)
        if self.cls_head is not None:
            out["logits"] = self.cls_head(features)
        if self.config.has_reg:
            volume: Tensor | None = None
            if self.reg_head is not None:
                learned = features if poly is None else features[:, : self.reg_head.in_features]
                volume = self.reg_head(learned).squeeze(1)
            if self.tactile_reg is not None and poly is not None:
                law = self.tactile_reg(poly).squeeze(1)
                volume = law if volume is None else volume + law
            assert volume is not None
            out["volume"] = volume
        return out

    def _touch_features(self, tactile: Tensor) -> tuple[Tensor, Tensor | None]:
        """The tactile branch's features, and its ``poly2`` expansion (None for ``fc``)."""
        if self.skin_adapter is not None:
            tactile = self.skin_adapter(tactile)
        if self.tactile_poly is not None:
            poly = self.tactile_poly(tactile)
            return poly, poly
        assert self.tactile_fc is not None
        return self.relu(self.tactile_fc(tactile)), None

    def touch(self, tactile: Tensor) -> dict[str, Tensor]:
        """The outputs of the touch branch alone, as a tactile-only model of the task returns
        them (``volume``, ``logits``): a tactile-only model's own, a late-fused model's touch
        heads. A concatenating fused model has no touch-only output (ValueError)."""
        if self.config.modality == "tactile":
            return self.forward(None, tactile)
        if self.config.fusion != "late":
            raise ValueError(f"a {self.config.fusion}-fused model has no touch-only output")
        features, poly = self._touch_features(tactile)
        out: dict[str, Tensor] = {}
        if self.tactile_reg is not None and poly is not None:
            out["volume"] = self.tactile_reg(poly).squeeze(1)
        else:
            assert self.touch_head is not None
            out["volume"] = self.touch_head(features).squeeze(1)
        if self.touch_cls is not None:
            out["logits"] = self.touch_cls(features)
        return out

    def _late(self, parts: list[Tensor], poly: Tensor | None) -> dict[str, Tensor]:
        """Late fusion's outputs: each branch's own heads (``volume_image``, ``volume_touch``,
        ``logits_image``, ``logits_touch``) and their mix at the weight ``w``: the volume
        ``touch + w * (image - touch)`` and, for a class head, ``(1 - w) * log_softmax(touch) +
        w * log_softmax(image)`` as ``logits``."""
        assert self.reg_head is not None
        out: dict[str, Tensor] = {}
        w = self.fusion_weight
        image_volume = self.reg_head(parts[0]).squeeze(1)
        if self.tactile_reg is not None and poly is not None:
            touch_volume = self.tactile_reg(poly).squeeze(1)
        else:
            assert self.touch_head is not None
            touch_volume = self.touch_head(parts[1]).squeeze(1)
        out["volume_image"] = image_volume
        out["volume_touch"] = touch_volume
        out["volume"] = touch_volume + w.to(touch_volume.dtype) * (image_volume - touch_volume)
        if self.cls_head is not None and self.touch_cls is not None:
            image_logits = self.cls_head(parts[0])
            touch_logits = self.touch_cls(parts[1])
            out["logits_image"] = image_logits
            out["logits_touch"] = touch_logits
            wl = w.to(image_logits.dtype)
            out["logits"] = (1 - wl) * touch_logits.log_softmax(1) + wl * image_logits.log_softmax(
                1
            )
        return out

    @torch.no_grad()
    def warm_start(self, tactile: Tensor, target: Tensor, *, alpha: float) -> None:
        """Fit a ``poly2`` branch's statistics on the training rows' normalised tactile inputs
        ``(N, d)`` and start the regression head at the ridge solution for ``target`` (the
        normalised volume, ``(N,)``), with the image weights of a fused model at zero: training
        starts from the touch-only law, and the image branch learns what it adds. The law's
        weights train on with the preset's ``warm_lr_scale`` times the learning rate.

        ``alpha`` is the ridge penalty on the standardised columns (chosen by the caller on the
        training rows only). Does nothing for an ``fc`` branch.
        """
        if self.tactile_poly is None:
            return
        self.tactile_poly.fit(tactile)
        if self.tactile_reg is None:
            return
        y = target.double()
        y_mean = y.mean()
        n_out = self.tactile_poly.n_out
        gram = alpha * torch.eye(n_out, dtype=torch.float64)
        xty = torch.zeros(n_out, dtype=torch.float64)
        for rows in torch.split(torch.arange(len(tactile)), _FIT_ROWS):
            cols = self.tactile_poly(tactile[rows].float()).double()
            gram += cols.T @ cols
            xty += cols.T @ (y[rows] - y_mean)
        w = torch.linalg.solve(gram, xty)  # columns are centred: no intercept
        self.tactile_reg.weight.copy_(w.to(self.tactile_reg.weight.dtype)[None])
        self.tactile_reg.bias.fill_(float(y_mean))


def build_model(config: ModelConfig, *, initialise: bool = True) -> VisuoTactileNet:
    """The network ``config`` describes. ``initialise=False``: the ResNet's tensors are left
    unallocated (meta device), for a caller that assigns every one of them from a state dict
    (``load_state_dict(..., assign=True)``); it saves the backbone's random initialisation, most
    of the time a checkpoint takes to load."""
    return VisuoTactileNet(config, initialise=initialise)


# -- ImageNet weights --------------------------------------------------------------------------


def load_pretrained(model: VisuoTactileNet, path: Path) -> int:
    """Load ImageNet ResNet-34 weights in torchvision's naming into the image branch.

    ``path`` is a torchvision ``resnet34-*.pth`` state dict (read with ``weights_only``) or a
    ``.safetensors`` file. ``fc.*`` (the ImageNet classifier) is dropped; every other key must
    match the backbone exactly in name and shape, or :class:`CheckpointError` names the first
    mismatches. Returns the number of tensors loaded. A ``module.`` prefix (DataParallel) is
    stripped.
    """
    if model.backbone is None:
        raise CheckpointError(
            f"--pretrained {path}: a {model.config.modality} model has no image branch"
        )
    raw = read_tensor_file(Path(path))
    state = {
        k.removeprefix("module."): v
        for k, v in raw.items()
        if not k.removeprefix("module.").startswith("fc.")
    }
    expected = model.backbone.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise CheckpointError(
            f"{path}: not a torchvision resnet34 state dict "
            f"({len(missing)} keys missing, e.g. {missing[:3]}; "
            f"{len(unexpected)} unexpected, e.g. {unexpected[:3]})"
        )
    wrong = [
        f"{k} {tuple(state[k].shape)} != {tuple(v.shape)}"
        for k, v in expected.items()
        if tuple(state[k].shape) != tuple(v.shape)
    ]
    if wrong:
        raise CheckpointError(f"{path}: {len(wrong)} tensors have the wrong shape, e.g. {wrong[0]}")
    model.backbone.load_state_dict(state, strict=True)
    return len(state)
