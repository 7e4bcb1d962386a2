"""The training loss: lambda1 * cross-entropy + lambda2 * MSE (Zhu et al.: 1 and 100).

The regression target is the volume divided by the label scheme's maximum volume, so the MSE
is on a 0-1 scale and the paper's weighting balances it against the cross-entropy over bins.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor

from training.model import ModelConfig


def task_loss(
    out: dict[str, Tensor],
    *,
    volume_norm: Tensor,
    label: Tensor,
    config: ModelConfig,
    lambda_cls: float,
    lambda_reg: float,
) -> tuple[Tensor, dict[str, float]]:
    """The loss for the model's task and its parts (as floats, for the progress line).

    Classification-only: CE; regression-only: MSE; multi-task: ``lambda_cls * CE + lambda_reg
    * MSE``. Single-task losses are unweighted, as their scale does not change the optimum.
    A late-fused model's CE and MSE are the sums of its two branches' heads'
    (:class:`training.model.ModelConfig`).
    """
    parts: dict[str, Tensor] = {}
    if config.has_cls and config.fusion == "late":
        parts["ce"] = F.cross_entropy(out["logits_touch"].float(), label) + F.cross_entropy(
            out["logits_image"].float(), label
        )
    elif config.has_cls:
        parts["ce"] = F.cross_entropy(out["logits"].float(), label)
    if config.fusion == "late":
        # each branch's head learns the volume on its own (as its single-modality model
        # would); their weight is chosen after training, from held-out frames
        parts["mse"] = F.mse_loss(out["volume_touch"].float(), volume_norm) + F.mse_loss(
            out["volume_image"].float(), volume_norm
        )
    elif config.has_reg:
        parts["mse"] = F.mse_loss(out["volume"].float(), volume_norm)
    if config.task == "multi":
        total = lambda_cls * parts["ce"] + lambda_reg * parts["mse"]
    else:
        total = next(iter(parts.values()))
    return total, {k: float(v.detach()) for k, v in parts.items()}
