"""Static pictures of a replay (``vt-replay --plots DIR``), for reports where no viewer runs."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from replay.replayer import ReplayResult
from schemas.errors import OutputExistsError


def plot_replay(result: ReplayResult, folder: Path) -> Path:
    """Estimate (with the checkpoint's interval as a band), filtered volume, ground truth,
    target and pump command over time, as a PNG.

    Written as ``<folder>/replay_<trial_id>.png``; refuses to overwrite.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"replay_{result.trial_id}.png"
    if path.exists():
        raise OutputExistsError(path, "pass another --plots folder")
    t = (result.times_ns - (result.times_ns[0] if result.times_ns.size else 0)) / 1e9
    fig, (ax, ax2) = plt.subplots(
        2, 1, figsize=(9, 5), sharex=True, gridspec_kw={"height_ratios": [3, 1]}
    )
    ax.plot(t, result.ground_truth_ml, color="black", lw=1.5, label="ground truth")
    ax.plot(t, result.estimate_ml, color="tab:blue", lw=1.0, label="estimate")
    if result.low_ml.shape == t.shape and np.isfinite(result.low_ml).any():
        level = f" ({100 * result.interval_level:.0f} %)" if result.interval_level else ""
        ax.fill_between(
            t,
            result.low_ml,
            result.high_ml,
            where=np.isfinite(result.low_ml),
            color="tab:blue",
            alpha=0.15,
            lw=0,
            label=f"interval{level}",
        )
    if result.filtered:
        ax.plot(t, result.filtered_ml, color="tab:green", lw=1.5, label="filtered")
    if result.target_ml is not None:
        ax.axhline(result.target_ml, color="tab:red", lw=0.8, ls="--", label="target")
    if result.stop_time_ns is not None and result.times_ns.size:
        stop_s = (result.stop_time_ns - result.times_ns[0]) / 1e9
        ax.axvline(stop_s, color="tab:red", lw=0.8, label=f"pump stop ({stop_s:.1f} s)")
    ax.set_ylabel("volume (ml)")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"{result.trial_id}: {result.model_id}", fontsize=9)
    pump = np.array([np.nan if c is None else float(c) for c in result.pump_command])
    ax2.step(t, pump, where="post", color="tab:red")
    ax2.set_ylabel("pump cmd")
    ax2.set_xlabel("log time since the first step (s)")
    ax2.set_ylim(-0.1, 1.1)
    ax2.set_yticks([0, 1], ["off", "on"])
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    os.replace(tmp, path)
    return path
