"""Training curves: one PNG per variant (loss and MAE per epoch, every fold and the final model).

Every epoch is a marker as well as a point of the line, so a one-epoch run still shows its
values."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.ticker import MaxNLocator


def plot_curves(path: Path, variant: str, histories: dict[str, list[dict[str, Any]]]) -> None:
    """``histories``: ``{"fold 1": [epoch records], ..., "final": [...]}`` (folds numbered from
    1, as the console's "fold 1/3"); written atomically. Every line is in its panel's legend:
    the training loss per fold, and each fold's training MAE (dashed, the running mean over the
    epoch) and held-out MAE (solid)."""
    fig, (ax_loss, ax_mae) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for name, hist in histories.items():
        if not hist:
            continue
        epochs = [h["epoch"] + 1 for h in hist]
        # a line through one point draws nothing: a marker on every epoch keeps short runs visible
        style = {"marker": "o", "markersize": 3 if len(hist) > 1 else 5}
        line = ax_loss.plot(epochs, [h["train_loss"] for h in hist], label=name, **style)[0]
        color = line.get_color()
        ax_mae.plot(
            epochs,
            [h["train_mae_ml"] for h in hist],
            color=color,
            ls="--",
            label=f"{name} training",
            **style,
        )
        val = [(h["epoch"] + 1, h["val_mae_ml"]) for h in hist if h.get("val_mae_ml") is not None]
        if val:
            ax_mae.plot(*zip(*val, strict=True), color=color, label=f"{name} held out", **style)
    ax_loss.set(title=f"{variant}: training loss", xlabel="epoch", ylabel="loss")
    ax_loss.set_yscale("log")
    ax_mae.set(title="MAE (training: running mean over the epoch)", xlabel="epoch", ylabel="ml")
    for ax in (ax_loss, ax_mae):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # epochs are whole
        if ax.get_legend_handles_labels()[0]:  # no empty legend (matplotlib warns of one)
            ax.legend(fontsize=7)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.png")
    try:
        fig.savefig(tmp, dpi=100)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
