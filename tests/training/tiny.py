"""Tiny models for the training tests: a preset of one optimizer step per epoch and the
:class:`FitSpec` of a variant on a test dataset. ResNet-34's cost is its 21M parameters, so
the tests keep the number of steps and the input size small."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import torch

from training.data import LoadedDataset
from training.model import ModelConfig
from training.presets import Preset, cpu
from training.train import FitSpec


def tiny_preset(**changes: object) -> Preset:
    """The ``cpu`` preset at 16 px, 4 epochs of one 16-row batch, fp32, no loader workers."""
    base = replace(
        cpu(),
        epochs=4,
        batch_size=16,
        input_size=16,
        frames_per_trial=None,
        eval_frames_per_trial=None,
        bf16_cpu=False,
        num_workers=0,
        milestones=(),
    )
    return replace(base, **changes)  # type: ignore[arg-type]


def tiny_spec(
    data: LoadedDataset,
    modality: str = "tactile",
    task: str = "reg",
    preset: Preset | None = None,
    **changes: Any,
) -> FitSpec:
    """``<modality>-<task>`` on ``data``'s classes, seed 0 on the CPU without autocast; the
    preset defaults to ``cpu`` at 16 px."""
    spec = FitSpec(
        variant=f"{modality}-{task}",
        config=ModelConfig(modality, task, data.manifest.n_classes),  # type: ignore[arg-type]
        preset=replace(cpu(), input_size=16) if preset is None else preset,
        seed=0,
        device=torch.device("cpu"),
        autocast=False,
    )
    return replace(spec, **changes)
