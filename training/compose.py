"""A late-fused model made of two separately trained ones (the preset's ``fusion = "separate"``).

The fused network of ``fusion = "late"`` (:class:`training.model.VisuoTactileNet`) has, per
branch, the layers of that branch's single-modality model and its own heads: the image branch
is a vision-only model's ``backbone``, ``image_fc``, ``reg_head`` and ``cls_head``; the tactile
branch is a tactile-only model's ``tactile_poly`` and ``tactile_reg`` (``poly2``) or
``tactile_fc`` with its ``reg_head`` as ``touch_head`` (``fc``), and its ``cls_head`` as
``touch_cls``. So the two models of a run, each trained exactly as its own row of the table,
are copied into that network tensor for tensor, and the volume it serves is ``touch + w *
(image - touch)`` with ``w`` chosen on held-out errors (:func:`training.held_out.late_weights`).
Nothing is trained here: a fused model made so can only differ from its tactile part by what
the weight gives the image. :func:`compose_variant` makes a run's composed variant (its folds
from the parts' held-out volumes, its checkpoint from their all-data models).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch

from schemas.errors import ConfigError
from training.checkpoint import ModelInfo, load_calibrated, save_checkpoint
from training.data import LoadedDataset
from training.ddp import DistContext
from training.folds import Fold
from training.held_out import (
    PREDICTIONS,
    FoldResult,
    HeldOut,
    VariantResult,
    fuse_fold,
    late_weights,
    variant_interval,
)
from training.jsonfile import write_json
from training.model import ModelConfig, VisuoTactileNet, build_model
from training.plan import ExperimentPlan, Variant

_IMAGE = ("backbone.", "image_fc.", "reg_head.", "cls_head.")
"""A vision-only model's tensors, named as the late-fused network's image branch names them."""
_TOUCH = {"reg_head.": "touch_head.", "cls_head.": "touch_cls."}
"""A tactile-only model's heads, renamed to the late-fused network's tactile heads (its
``tactile_poly``, ``tactile_reg`` and ``tactile_fc`` keep their names)."""


def fused_config(tactile: ModelConfig, vision: ModelConfig) -> ModelConfig:
    """The late-fused network's structure for a tactile-only model's ``tactile`` config and a
    vision-only model's ``vision`` config (its image branch: the backbone and its width)."""
    return replace(
        tactile,
        modality="fused",
        fusion="late",
        backbone=vision.backbone,
        image_features=vision.image_features,
    )


def compose_late(
    vision: tuple[VisuoTactileNet, ModelInfo],
    tactile: tuple[VisuoTactileNet, ModelInfo],
    *,
    weight: float,
    variant: str,
) -> tuple[VisuoTactileNet, ModelInfo]:
    """The late-fused model of ``vision`` and ``tactile`` (each a model and its info, of the
    same task, trained on the same rows) at the image weight ``weight``, named ``variant``.

    Raises ValueError when the two are not a vision-only and a tactile-only model of one task
    and one label scheme (classes, bin width, range, rule). The image geometry is the vision
    model's, the tactile input and its statistics the tactile model's.
    """
    (v_model, v_info), (t_model, t_info) = vision, tactile
    v_cfg, t_cfg = v_info.config, t_info.config
    if v_cfg.modality != "vision" or t_cfg.modality != "tactile":
        raise ValueError(
            f"need a vision and a tactile model, got {v_info.variant}, {t_info.variant}"
        )
    if v_cfg.task != t_cfg.task or not t_cfg.has_reg:
        raise ValueError(f"{v_info.variant} and {t_info.variant}: one regression or multi task")
    same = ("n_classes", "bin_width_ml", "max_volume_ml", "label_rule")
    differ = [k for k in same if getattr(v_info, k) != getattr(t_info, k)]
    if differ:
        raise ValueError(f"{v_info.variant} and {t_info.variant} differ in {', '.join(differ)}")
    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"image weight {weight}: expected 0 to 1")
    config = fused_config(t_cfg, v_cfg)
    model = build_model(config)
    state: dict[str, torch.Tensor] = {}
    for key, value in v_model.state_dict().items():
        if key.startswith(_IMAGE):
            state[key] = value
    for key, value in t_model.state_dict().items():
        prefix = next((p for p in _TOUCH if key.startswith(p)), None)
        state[key if prefix is None else _TOUCH[prefix] + key[len(prefix) :]] = value
    state["fusion_weight"] = torch.tensor([float(weight)])
    model.load_state_dict(state, strict=True)  # every tensor of the fused network, no other
    info = replace(
        t_info,
        config=config,
        variant=variant,
        input_size=v_info.input_size,
        resize_size=v_info.resize_size,
        stored_size=v_info.stored_size,
        image_fit=v_info.image_fit,
        image_roi_px=v_info.image_roi_px,
        image_window_px=v_info.image_window_px,
        image_mean=v_info.image_mean,
        image_std=v_info.image_std,
        autocast_bf16=v_info.autocast_bf16,
        channels_last=v_info.channels_last,
        interval_ml=None,
        model_id="",
        epochs=max(v_info.epochs, t_info.epochs),
    )
    return model.eval(), info


def compose_variant(
    plan: ExperimentPlan,
    data: LoadedDataset,
    ctx: DistContext,
    variant: Variant,
    folds: list[Fold],
    results: dict[str, VariantResult],
) -> VariantResult:
    """A ``fusion = "separate"`` variant: made of the run's vision-only and tactile-only results
    of its task (:meth:`ExperimentPlan.parts_of`, trained before it), nothing trained. Each
    fold's held-out volumes are its parts' (each clipped to the label range, as their rows
    score them) mixed at the weight chosen on the other folds, its class accuracy the tactile
    part's (weight 0, as ``training.experiment`` records a late-fused fold's); the all-data
    model is the parts' all-data models composed (:func:`compose_late`) at the weight over all
    folds, with its own interval."""
    parts = plan.parts_of(variant)
    vision, tactile = (results[p.name] for p in parts)
    vdir = plan.out / variant.name
    held = []
    for v, t in zip(vision.folds, tactile.folds, strict=True):
        if (
            v.held_out is None
            or t.held_out is None
            or not np.array_equal(v.held_out.rows, t.held_out.rows)
        ):
            raise ConfigError(f"{variant.name}: its parts' held-out frames differ; retrain them")
        h = t.held_out
        heads = {"touch": h.pred_ml, "image": v.held_out.pred_ml}
        held.append(HeldOut(h.rows, h.trial_id, h.pred_ml, h.true_ml, heads))
    per_fold, overall = late_weights(held)
    result = VariantResult(fusion_weight=overall)
    for t, h, weight, fold in zip(tactile.folds, held, per_fold, folds, strict=True):
        fused, metrics = fuse_fold(h, weight, t.metrics, max_volume_ml=data.manifest.max_volume_ml)
        result.folds.append(FoldResult(metrics, [], fused))
        if ctx.is_main:
            fdir = vdir / f"fold{fold.index}"
            fdir.mkdir(parents=True, exist_ok=True)
            fused.save(fdir / PREDICTIONS)
            record = {
                "metrics": metrics.to_dict(),
                "history": [],
                "fusion_weight": weight,
                "parts": [p.name for p in parts],
            }
            write_json(fdir / "metrics.json", record)
    result.interval = variant_interval(result)
    if plan.final_models and ctx.is_main:
        _compose_final(plan, variant, result)
    ctx.barrier()
    return result


def _compose_final(plan: ExperimentPlan, variant: Variant, result: VariantResult) -> None:
    """``<variant>/model.ckpt``: its parts' all-data models composed at the weight over all
    folds, with the interval of its own held-out errors."""
    parts = [load_calibrated(plan.out / p.name / "model.ckpt") for p in plan.parts_of(variant)]
    model, info = compose_late(
        parts[0][:2], parts[1][:2], weight=float(result.fusion_weight or 0.0), variant=variant.name
    )
    interval = result.interval
    if interval is not None and math.isfinite(interval.half_width_ml):
        info.interval_ml = float(interval.half_width_ml)
        info.interval_level = float(interval.level)
    # the image branch is the vision part's: so are its calibration images
    save_checkpoint(plan.out / variant.name / "model.ckpt", model, info, calibration=parts[0][2])
