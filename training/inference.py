"""From network outputs to millilitres, and the estimator-facing :func:`predict`.

:func:`volumes_from_outputs` is the one rule turning heads into a volume, used by the training
evaluation and by :func:`predict` alike:

- regression and multi-task models: the regression head times ``max_volume_ml``, clipped to
  ``[0, max_volume_ml]`` (a volume outside the labelled range is not physical for the container);
- classification-only models: the centre of the most probable 10 ml bin.

In a multi-task model the classification head shapes the shared features during training (the
cross-entropy term); at inference its softmax is returned beside the volume as class
probabilities (a confidence signal), but the volume comes from the regression head.
"""

from __future__ import annotations

from collections.abc import Sequence
from contextlib import nullcontext
from typing import Any

import numpy as np
import torch
from torch import Tensor

from schemas.tactile import N_CHANNELS
from training.checkpoint import ModelInfo
from training.model import ModelConfig, VisuoTactileNet
from training.preprocess import normalise_images, prepare_image, prepare_tactile
from training.runtimes import Runner

Baseline = Tensor | np.ndarray | Sequence[float] | Sequence[Sequence[float]]
"""A pre-contact baseline: ``(27,)`` for every observation or ``(N, 27)``, one per observation."""


def volumes_from_outputs(
    out: dict[str, Tensor],
    *,
    config: ModelConfig,
    max_volume_ml: float,
    bin_width_ml: float,
    image_weight: Tensor | np.ndarray | None = None,
) -> Tensor:
    """Predicted volumes (B,) in millilitres, float32, from a forward pass's outputs.

    ``image_weight``: for a late-fused model, the image head's weight per observation in place
    of the model's own (NaN: the model's own): 1 where the touch is unfamiliar, 0 where the
    camera is not to be trusted (the estimator's choice, docs/safety.md)."""
    if config.has_reg:
        volume = out["volume"].float()
        if image_weight is not None and "volume_image" in out and "volume_touch" in out:
            w = torch.as_tensor(np.asarray(image_weight, np.float32), device=volume.device)
            touch, image = out["volume_touch"].float(), out["volume_image"].float()
            volume = torch.where(torch.isnan(w), volume, touch + w * (image - touch))
        return (volume * max_volume_ml).clamp(0.0, max_volume_ml)
    labels = out["logits"].argmax(dim=1).float()
    return bin_width_ml * labels + bin_width_ml / 2


def autocast_context(device: torch.device, *, enabled: bool) -> Any:
    """bf16 autocast on the model's device type when enabled (CPU AMX or CUDA), else nothing."""
    if not enabled or device.type not in ("cpu", "cuda"):
        return nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


GripForce = Tensor | np.ndarray | Sequence[float] | float


def _grip(info: ModelInfo, grip_force_n: GripForce | None) -> GripForce | None:
    """The grip force a model reads (None for one that does not); ValueError when it is missing."""
    if info.config.tactile_inputs == N_CHANNELS:
        return None
    if grip_force_n is None:
        raise ValueError(f"{info.variant} reads the gripper's measured force; none was given")
    return grip_force_n


def forward_batch(
    model: VisuoTactileNet,
    info: ModelInfo,
    images_u8: Tensor | None,
    tactile_ut: Tensor | None,
    *,
    baseline_ut: Baseline | None = None,
    grip_force_n: Tensor | np.ndarray | Sequence[float] | float | None = None,
    runner: Runner | None = None,
) -> dict[str, Tensor]:
    """Normalise a uint8 image batch and a raw tactile batch and run the model (no grad).

    The tactile values are as logged; ``baseline_ut`` is their trial's pre-contact baseline
    (:func:`schemas.tactile.pre_contact_baseline`), needed by a model whose
    ``info.tactile_input`` is ``tared`` (:func:`training.preprocess.prepare_tactile`);
    ``grip_force_n`` the gripper's measured force (N) per observation, read by a model whose
    ``config.tactile_inputs`` is 28 (ignored otherwise). ``runner``: the runtime that executes
    the forward pass (:func:`training.runtimes.build_runner`); None: the model itself, under
    bf16 autocast when ``info.autocast_bf16`` says it was evaluated so.
    """
    device = next(model.parameters()).device
    cfg = info.config
    image = None
    if cfg.uses_image:
        if images_u8 is None:
            raise ValueError(f"{info.variant} needs images")
        layout = info.channels_last if runner is None else runner.channels_last
        image = normalise_images(images_u8.to(device), channels_last=layout)
    tactile = None
    if cfg.uses_tactile:
        if tactile_ut is None:
            raise ValueError(f"{info.variant} needs tactile values")
        tactile = prepare_tactile(
            tactile_ut,
            baseline_ut,
            mode=info.tactile_input,
            mean=info.tactile_mean,
            std=info.tactile_std,
            device=device,
            grip_force_n=_grip(info, grip_force_n),
        )
    if runner is not None:
        with torch.inference_mode():
            return runner.forward(image, tactile)
    with torch.inference_mode(), autocast_context(device, enabled=info.autocast_bf16):
        return model(image, tactile)


def model_image(image: bytes | np.ndarray, info: ModelInfo) -> Tensor:
    """One JPEG or BGR frame as the checkpoint's network sees it, uint8 ``(3, height, width)``
    of ``info.input_hw``: :func:`training.preprocess.prepare_image` with the checkpoint's
    geometry (cut to ``info.image_roi_px`` and fitted as the labeler does when it is a raw
    camera frame; then its image window, ``info.image_window_px``, if it has one)."""
    return prepare_image(
        image,
        input_size=info.input_size,
        stored_size=info.stored_size,
        image_fit=info.image_fit,
        roi_px=info.image_roi_px,
        window_px=info.image_window_px,
    )


def predict_batch(
    model: VisuoTactileNet,
    info: ModelInfo,
    images: Sequence[bytes | np.ndarray] | None,
    tactile_ut: np.ndarray | Sequence[Sequence[float]] | None,
    *,
    baseline_ut: Baseline | None = None,
    grip_force_n: np.ndarray | Sequence[float] | float | None = None,
    runner: Runner | None = None,
    image_weight: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Volumes (N,) in ml and class probabilities (N, n_classes) or None, for N observations.

    ``images`` are JPEG bytes or BGR uint8 arrays (ignored, may be None, for tactile-only
    models): a stored pair's image, or a raw camera frame, which is cut to
    ``info.image_roi_px`` and fitted as the labeler does (:func:`prepare_image`).
    ``tactile_ut`` is ``(N, 27)`` microtesla in schemas.tactile order (ignored, may be None,
    for vision-only models); ``baseline_ut`` the grasp's pre-contact baseline, ``(27,)`` for
    all or ``(N, 27)``, required when ``info.tactile_input`` is ``tared`` (ValueError without).
    ``runner``: the runtime of the forward pass (:func:`forward_batch`). ``image_weight``: see
    :func:`volumes_from_outputs`.
    """
    cfg = info.config
    images_u8 = None
    if cfg.uses_image and images is not None:
        images_u8 = torch.stack([model_image(im, info) for im in images])
    tactile = None
    if cfg.uses_tactile and tactile_ut is not None:
        tactile = torch.as_tensor(np.asarray(tactile_ut, dtype=np.float32)).reshape(-1, 27)
    model.eval()
    out = forward_batch(
        model,
        info,
        images_u8,
        tactile,
        baseline_ut=baseline_ut,
        grip_force_n=grip_force_n,
        runner=runner,
    )
    volumes = volumes_from_outputs(
        out,
        config=cfg,
        max_volume_ml=info.max_volume_ml,
        bin_width_ml=info.bin_width_ml,
        image_weight=image_weight,
    )
    probs = torch.softmax(out["logits"].float(), dim=1).cpu().numpy() if cfg.has_cls else None
    return volumes.cpu().numpy().astype(np.float64), probs


def predict(
    model: VisuoTactileNet,
    info: ModelInfo,
    image: bytes | np.ndarray | None,
    tactile_ut: np.ndarray | Sequence[float] | None,
    *,
    baseline_ut: np.ndarray | Sequence[float] | None = None,
    grip_force_n: float | None = None,
    runner: Runner | None = None,
    image_weight: float | None = None,
) -> tuple[float, np.ndarray | None]:
    """One observation: ``(volume_ml, class_probs or None)``; see :func:`predict_batch`
    (``baseline_ut``: the grasp's ``(27,)`` pre-contact baseline, for a tared model;
    ``grip_force_n``: the gripper's measured force, for a model that reads it; ``runner``: the
    runtime of the forward pass; ``image_weight``: see :func:`volumes_from_outputs`, NaN
    the model's own)."""
    volumes, probs = predict_batch(
        model,
        info,
        None if image is None else [image],
        None if tactile_ut is None else np.asarray(tactile_ut, dtype=np.float32).reshape(1, -1),
        baseline_ut=baseline_ut,
        grip_force_n=None if grip_force_n is None else [grip_force_n],
        runner=runner,
        image_weight=None if image_weight is None else np.asarray([image_weight]),
    )
    return float(volumes[0]), None if probs is None else probs[0]
