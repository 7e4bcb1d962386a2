"""``vt-train DATASET --finetune CKPT``: a checkpoint adapted to another skin unit or rig.

A fine-tuned model is its parent's network, started from the parent's weights, trained on the
new dataset's trials in two stages (docs/training.md, "Fine-tuning to a new skin"):

1. **The skin's map.** A model that reads the skin gains a :class:`training.model.SkinAdapter`
   in front of its tactile branch: a 3x3 map per taxel from the new skin's normalised field to
   the one the parent was trained on. It is fitted alone, the rest of the network frozen, by
   full-batch L-BFGS on the touch branch's own loss (:meth:`VisuoTactileNet.touch`), with a
   small ridge penalty that holds it to the identity. The parent's input statistics are kept, so
   the map, not new statistics, absorbs the other skin's gains and offsets.
2. **The image branch.** Then the preset's fine-tuning epochs (:func:`finetune_preset`) of the
   normal training loop at a tenth of the preset's learning rate, for a model with an image
   branch: it adapts to another camera or scene. The touch side stays as stage 1 left it
   (:func:`freeze_touch`); a tactile-only model stops after stage 1, which measured better
   than training its law on a few trials too (docs/training.md). A concatenating fused model
   (the ``paper`` preset's) has no touch side of its own: stage 2 trains all of it, its skin
   map included.

The checkpoint records its lineage (:attr:`ModelInfo.parent_model_id`,
:attr:`ModelInfo.lineage`); its skins, interval and novelty calibration are those of the new
dataset, from the fine-tuning run's own folds.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch

from schemas.errors import ConfigError
from schemas.tactile import N_CHANNELS
from training.checkpoint import ModelInfo, load_checkpoint
from training.data import LoadedDataset, tactile_inputs
from training.losses import task_loss
from training.model import ModelConfig, VisuoTactileNet
from training.preprocess import normalise_tactile
from training.presets import Preset

ADAPTER_PENALTY: Final = 1e-2
"""Ridge penalty of the skin's map on its offsets from the identity (``D`` and ``b``), in
units of the task loss (100 x the MSE of the normalised volume, plus the cross-entropy): on
skin 777 (10 and 20 trials) penalties from 1e-3 to 1e-1 of it gave 4.7-5.4 ml, a flat
optimum; bench/skin_transfer.py measures it on skins it was not chosen on."""
ADAPTER_ITERATIONS: Final = 200
"""L-BFGS iterations of the map's fit (it converges in well under this on 2-20 trials)."""
LR_SCALE: Final = 0.1
"""The fine-tuning epochs' learning rate, as a fraction of the preset's."""


@dataclass(frozen=True, slots=True)
class Parent:
    """The checkpoint a fine-tuning run starts from."""

    path: Path
    info: ModelInfo
    weights: dict[str, torch.Tensor] = field(repr=False, compare=False)
    """Its network's weights, read and checked once for every model of the run."""

    @classmethod
    def read(cls, path: Path) -> Parent:
        """The checkpoint, checked as a model to serve is (:class:`CheckpointError` for a bad
        file)."""
        if not path.is_file():
            raise ConfigError(f"--finetune {path}: no such checkpoint file")
        model, info = load_checkpoint(path)
        return cls(path, info, model.state_dict())

    def check_dataset(self, data: LoadedDataset) -> None:
        """Refuse a dataset labelled otherwise than the parent's (its bins and volume scale)."""
        p, m = self.info, data.manifest
        mine = (p.bin_width_ml, p.max_volume_ml, p.label_rule, p.n_classes)
        theirs = (m.bin_width_ml, m.max_volume_ml, m.label_rule, m.n_classes)
        if tuple(map(str, mine)) != tuple(map(str, theirs)):
            raise ConfigError(
                f"--finetune {self.path}: its model was trained on {p.n_classes} classes of "
                f"{p.bin_width_ml:g} ml up to {p.max_volume_ml:g} ml ({p.label_rule}), the "
                f"dataset has {m.n_classes} of {m.bin_width_ml:g} ml up to "
                f"{m.max_volume_ml:g} ml ({m.label_rule}); label it as the parent's was"
            )

    def config(self) -> ModelConfig:
        """The fine-tuned model's structure: the parent's, with a skin map if it reads the
        skin (kept if the parent already has one)."""
        return replace(self.info.config, skin_adapter=self.info.config.uses_tactile)

    def lineage(self) -> list[dict[str, Any]]:
        """The fine-tuned model's ancestors, nearest first: the parent, then its own lineage."""
        p = self.info
        return [
            {"model_id": p.model_id, "dataset_sha256": p.dataset_sha256, "skins": list(p.skins)},
            *p.lineage,
        ]


def finetune_preset(preset: Preset, modality: str, *, epochs: int | None) -> Preset:
    """The training protocol of the fine-tuning epochs (stage 2): the preset's, at
    :data:`LR_SCALE` times its learning rate, no warm-up or milestones; half its epochs (at
    least one) for a model with an image branch, none for a tactile-only model; ``epochs``
    overrides."""
    if epochs is None:
        epochs = 0 if modality == "tactile" else max(1, preset.epochs // 2)
    return replace(
        preset,
        name=f"{preset.name}-finetune",
        epochs=epochs,
        lr=preset.lr * LR_SCALE,
        warmup_epochs=0.0,
        milestones=(),
    )


def start_from(model: VisuoTactileNet, parent: Parent, info: ModelInfo) -> None:
    """Load the parent's weights into ``model`` (its structure plus a skin map at the
    identity) and make ``info`` the parent's input description with its lineage."""
    missing, unexpected = model.load_state_dict(parent.weights, strict=False)
    if unexpected or any(not k.startswith("skin_adapter.") for k in missing):
        raise ConfigError(f"--finetune {parent.path}: its weights do not fit its own network")
    p = parent.info
    info.tactile_mean, info.tactile_std = list(p.tactile_mean), list(p.tactile_std)
    info.parent_model_id = p.model_id
    info.lineage = parent.lineage()


def fit_skin_map(
    model: VisuoTactileNet,
    data: LoadedDataset,
    rows: np.ndarray,
    *,
    info: ModelInfo,
    preset: Preset,
) -> float:
    """Stage 1: fit the model's skin map on ``rows`` with everything else frozen; returns the
    final loss. A model without a map or without a touch-only output (a concatenating fused
    model) is left as it is: its map trains with the rest in stage 2."""
    adapter = model.skin_adapter
    cfg = model.config
    if adapter is None or not (cfg.modality == "tactile" or cfg.fusion == "late"):
        return float("nan")
    grip = cfg.tactile_inputs > N_CHANNELS
    z = normalise_tactile(
        tactile_inputs(data.pairs, rows, info.tactile_input, grip=grip),
        info.tactile_mean,
        info.tactile_std,
    )
    volume = torch.as_tensor(data.pairs.volume_ml[rows] / info.max_volume_ml, dtype=torch.float32)
    label = torch.as_tensor(data.pairs.label[rows], dtype=torch.int64)
    touch_cfg = replace(cfg, modality="tactile", fusion="concat")
    frozen = [p for p in model.parameters() if p.requires_grad]
    for p in frozen:
        p.requires_grad_(False)
    params = [adapter.delta, adapter.bias]
    for p in params:
        p.requires_grad_(True)
    was_training = model.training
    model.eval()  # the touch branch has no batch statistics; eval keeps it exact
    optimizer = torch.optim.LBFGS(
        params, lr=1.0, max_iter=ADAPTER_ITERATIONS, line_search_fn="strong_wolfe"
    )

    def closure() -> torch.Tensor:
        optimizer.zero_grad()
        loss, _ = task_loss(
            model.touch(z),
            volume_norm=volume,
            label=label,
            config=touch_cfg,
            lambda_cls=preset.lambda_cls,
            lambda_reg=preset.lambda_reg,
        )
        loss = loss + ADAPTER_PENALTY * (adapter.matrix().pow(2).sum() + adapter.bias.pow(2).sum())
        loss.backward()
        return loss

    try:
        final = float(optimizer.step(closure).detach())
    finally:
        for p in frozen:
            p.requires_grad_(True)
        model.train(was_training)
    return final


TOUCH_MODULES: Final = ("skin_adapter", "tactile_fc", "tactile_reg", "touch_head", "touch_cls")
"""The parts of a :class:`VisuoTactileNet` that only the touch side of a late-fused model
reads."""


def freeze_touch(model: VisuoTactileNet) -> int:
    """Stage 2 leaves a tactile-only or late-fused model's touch side as stage 1 fitted it:
    its parameters stop taking gradients (an optimizer skips them). Returns how many
    tensors were frozen."""
    cfg = model.config
    if not (cfg.modality == "tactile" or cfg.fusion == "late"):
        return 0
    frozen = 0
    for name in TOUCH_MODULES:
        module = getattr(model, name, None)
        if module is None:
            continue
        for p in module.parameters():
            p.requires_grad_(False)
            frozen += 1
    return frozen
