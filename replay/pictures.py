"""Pictures a user would rather look at than read: Table 1 as bars, a fill's estimate against
ground truth, and the Bx/Bz traces of a trial. PNGs via matplotlib's object API
(no display, no pyplot state).

``python -m replay.pictures --demo runs/demo`` draws the demo's three pictures.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from schemas import topics as T
from schemas.cli import ArgumentParser, run
from schemas.log import TrialLog, open_log
from schemas.tactile import BX, BZ, N_TAXELS
from training.model import MODALITIES, TASKS
from training.table import ROW_NAMES


def _phase_markers(ax: Axes, log: TrialLog, t0: int) -> None:
    for m in log.messages([T.EVENTS]):
        if m.message.phase and m.message.kind == m.message.PHASE:
            x = (m.log_time_ns - t0) / 1e9
            ax.axvline(x, color="0.7", lw=0.8, ls=":")
            ax.text(
                x,
                1.0,
                m.message.phase,
                transform=ax.get_xaxis_transform(),
                fontsize=7,
                rotation=90,
                va="top",
                ha="right",
                color="0.4",
            )


def plot_traces(log_path: Path, out: Path) -> Path:
    """Bx and Bz of the nine taxels against time, with the trial's phases."""
    log = open_log(log_path, allow_truncated=True)
    t0 = log.start_time_ns
    frames = [(m.log_time_ns, np.asarray(m.message.flux_ut)) for m in log.messages([T.TACTILE])]
    t = np.array([(ts - t0) / 1e9 for ts, _ in frames])
    flux = np.stack([f for _, f in frames])
    fig = Figure(figsize=(9, 5.5))
    axes = fig.subplots(2, 1, sharex=True)
    for ax, idx, name in ((axes[0], BX, "Bx"), (axes[1], BZ, "Bz")):
        colours = matplotlib.colormaps["viridis"](np.linspace(0, 1, N_TAXELS))
        for k, c in enumerate(idx):
            ax.plot(t, flux[:, c], color=colours[k], lw=1, label=f"taxel {k}")
        ax.set_ylabel(f"{name} (uT)")
        _phase_markers(ax, log, t0)
    axes[0].legend(ncol=5, fontsize=7, loc="lower left")
    axes[1].set_xlabel("time since trial start (s)")
    fig.suptitle(f"{log.metadata.trial_id}: tactile Bx / Bz per taxel ({log.metadata.rig} rig)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    return out


def plot_fill(log_path: Path, out: Path) -> Path:
    """A fill log's estimated (and filtered) volume against ground truth, with the pump state."""
    log = open_log(log_path, allow_truncated=True)
    t0 = log.start_time_ns
    gt = [((m.log_time_ns - t0) / 1e9, m.message.volume_ml) for m in log.messages([T.GROUND_TRUTH])]
    est = [
        ((m.log_time_ns - t0) / 1e9, m.message.volume_ml, m.message.filtered_volume_ml)
        for m in log.messages([T.ESTIMATE])
    ]
    pump = [((m.log_time_ns - t0) / 1e9, m.message.on) for m in log.messages([T.PUMP_STATE])]
    fig = Figure(figsize=(9, 4.5))
    ax = fig.subplots()
    if gt:
        ax.plot(*zip(*gt, strict=True), color="k", lw=2, label="ground truth")
    if est:
        te, ve, vf = (np.array(c) for c in zip(*est, strict=True))
        ax.plot(te, ve, ".", ms=3, color="tab:orange", label="estimate")
        if np.isfinite(vf).any():
            ax.plot(te, vf, color="tab:blue", lw=1.5, label="filtered estimate")
    shaded = False
    for (ts, on), nxt in zip(
        pump, [*pump[1:], (log.end_time_ns / 1e9 - t0 / 1e9, False)], strict=True
    ):
        if on:
            label = None if shaded else "pump on"
            ax.axvspan(ts, nxt[0], color="tab:green", alpha=0.1, lw=0, label=label)
            shaded = True
    target = log.metadata.target_volume_ml
    if target is not None:
        ax.axhline(target, color="tab:red", ls="--", lw=1, label=f"target {target:g} ml")
    _phase_markers(ax, log, t0)
    ax.set_xlabel("time since trial start (s)")
    ax.set_ylabel("volume (ml)")
    ax.legend(fontsize=8, loc="center left")
    title = f"{log.metadata.trial_id}: estimate vs ground truth"
    final = log.outcome.final_measured_volume_ml if log.outcome is not None else None
    if final is None and gt:
        final = gt[-1][1]
    if target is not None and final is not None and math.isfinite(final):
        title += f"\nended at {final:.1f} ml: E = |target - final| = {abs(target - final):.1f} ml"
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    return out


def plot_fills(summary_path: Path, out: Path) -> Path:
    """Every closed-loop fill of a vt-fill summary: the volume it ended at against its target,
    with the +-3 ml band."""
    summary = json.loads(summary_path.read_text())
    runs = [r for r in summary.get("runs_detail", []) if r.get("final_ml") is not None]
    fig = Figure(figsize=(7, 3.6))
    ax = fig.subplots()
    for i, r in enumerate(runs):
        target, final = float(r["target_ml"]), float(r["final_ml"])
        ok = abs(final - target) <= 3.0
        ax.plot([i], [final], "o", color="tab:green" if ok else "tab:red", ms=8)
        ax.annotate(f"{final - target:+.1f}", (i, final), textcoords="offset points",
                    xytext=(8, -4), fontsize=8)  # fmt: skip
        ax.fill_between([i - 0.4, i + 0.4], target - 3, target + 3, color="tab:grey", alpha=0.25)
        ax.plot([i - 0.4, i + 0.4], [target, target], color="tab:red", ls="--", lw=1)
    within = sum(abs(float(r["final_ml"]) - float(r["target_ml"])) <= 3.0 for r in runs)
    ax.set_xticks(range(len(runs)), [f"fill {i + 1}" for i in range(len(runs))])
    ax.set_ylabel("volume after the stop (ml)")
    ax.set_title(
        f"closed-loop fills: {within} of {len(runs)} within 3 ml of the target "
        "(dashed: target, grey: +-3 ml)"
    )
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    return out


def plot_table1(metrics_path: Path, out: Path) -> Path:
    """Bars of mean absolute error (ml) with standard errors, grouped like the paper's Table 1
    (``vt-train``'s metrics.json: rows = tasks, columns = modalities), only the tasks the run
    trained, and the closed-form references as dashed lines."""
    metrics = json.loads(metrics_path.read_text())
    rows = metrics["rows"]
    tasks = [
        ROW_NAMES[t] for t in TASKS if any(rows.get(ROW_NAMES[t], {}).get(m) for m in MODALITIES)
    ]
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    width = 0.25
    for j, modality in enumerate(MODALITIES):
        cells = [(i, rows.get(task, {}).get(modality)) for i, task in enumerate(tasks)]
        cells = [(i, c) for i, c in cells if c is not None]
        if cells:
            ax.bar(
                [i + (j - 1) * width for i, _ in cells],
                [c["mae_ml_mean"] for _, c in cells],
                width,
                yerr=[c["mae_ml_se"] or 0.0 for _, c in cells],
                capsize=3,
                label=modality,
            )
            for i, c in cells:  # the value above its error bar, not on it
                top = c["mae_ml_mean"] + (c["mae_ml_se"] or 0.0)
                ax.annotate(f"{c['mae_ml_mean']:.1f}", (i + (j - 1) * width, top),
                            textcoords="offset points", xytext=(0, 3), ha="center", fontsize=8)  # fmt: skip
    styles = iter(("--", ":", "-."))
    for kind, by_mode in (metrics.get("references") or {}).items():
        for mode, entry in by_mode.items():
            if entry and entry.get("mae_ml_mean") is not None:
                ax.axhline(entry["mae_ml_mean"], color="grey", lw=1, ls=next(styles, "--"),
                           label=f"reference {kind} ({mode}): {entry['mae_ml_mean']:.1f}")  # fmt: skip
    ax.set_xticks(range(len(tasks)), tasks)
    ax.set_ylabel("mean absolute error (ml)")
    ax.set_title("Table 1 analog: volume error by input and task (mean +/- SE over folds)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    return out


def _main(argv: Sequence[str] | None) -> int:
    parser = ArgumentParser(prog="vt-pictures", description=__doc__)
    parser.add_argument("--demo", type=Path, required=True, help="the demo's output folder")
    args = parser.parse_args(argv)
    demo: Path = args.demo
    plot_table1(demo / "train" / "metrics.json", demo / "table1.png")
    if (demo / "fills.json").is_file():
        plot_fills(demo / "fills.json", demo / "fills.png")
    fills = sorted((demo / "fills").glob("*.mcap"))
    if fills:
        plot_fill(fills[0], demo / "fill_estimate.png")
        plot_traces(fills[0], demo / "fill_traces.png")
    statics = sorted((demo / "raw").glob("*.mcap"))
    if statics:
        plot_traces(statics[0], demo / "static_traces.png")
    print(f"pictures written to {demo}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run("vt-pictures", _main, argv)


if __name__ == "__main__":
    sys.exit(main())
