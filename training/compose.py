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
the weight gives the image.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from training.checkpoint import ModelInfo
from training.model import ModelConfig, VisuoTactileNet, build_model

_IMAGE = ("backbone.", "image_fc.", "reg_head.", "cls_head.")
"""A vision-only model's tensors, named as the late-fused network's image branch names them."""
_TOUCH = {"reg_head.": "touch_head.", "cls_head.": "touch_cls."}
"""A tactile-only model's heads, renamed to the late-fused network's tactile heads (its
``tactile_poly``, ``tactile_reg`` and ``tactile_fc`` keep their names)."""


def fused_config(tactile: ModelConfig) -> ModelConfig:
    """The late-fused network's structure for a tactile-only model's ``tactile`` config."""
    return replace(tactile, modality="fused", fusion="late")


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
    and one label scheme, or their inputs disagree (image size, region, classes).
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
    differ += [] if v_cfg.n_classes == t_cfg.n_classes else ["config.n_classes"]
    if differ:
        raise ValueError(f"{v_info.variant} and {t_info.variant} differ in {', '.join(differ)}")
    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"image weight {weight}: expected 0 to 1")
    config = fused_config(t_cfg)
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
        image_mean=v_info.image_mean,
        image_std=v_info.image_std,
        autocast_bf16=v_info.autocast_bf16,
        channels_last=v_info.channels_last,
        interval_ml=None,
        model_id="",
        epochs=max(v_info.epochs, t_info.epochs),
    )
    return model.eval(), info
