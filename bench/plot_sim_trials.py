"""Plots of one static and one fill trial on the simulated rig, written to docs/img/sim_*.png.

    .venv/bin/python bench/plot_sim_trials.py [--out docs/img] [--seed 7]

- ``sim_static_tactile.png`` / ``sim_fill_tactile.png``: Bx and Bz of every taxel against time,
  with the protocol's phases shaded (the lift's Bx spike, the hold, the fill).
- ``sim_level_volume.png``: the flat-surface level against volume for several grip forces (the
  squeeze raises the level), with the fill trial's trajectory, and the level line measured in
  the fill trial's rendered frames (image rows, from the column colour profile).
- ``sim_frames_static.png`` / ``sim_frames_fill.png``: strips of rendered frames.

The trials are run by the recorder's protocol (``recorder.protocol.run_trial``, default
``ProtocolConfig``) on ``make_rig("sim")``; the phases shaded are those it entered. The fill is
open loop, as ``vt-record --fill-to-ml`` records it: the pump runs until its commanded volume
reaches the target.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from google.protobuf.message import Message

from recorder.protocol import run_trial
from rigs.factory import make_rig
from rigs.rig import TrialSpec
from rigs.sim import SimConfig, SimRig
from rigs.sim.cup import CupGeometry, level_mm
from schemas import topics
from schemas.messages import TrialEvent
from schemas.tactile import BX, BZ


class _TrialTrace:
    """Collects what a trial publishes (times in seconds after the trial's start), and the
    start of each protocol phase from the protocol's result."""

    def __init__(self, rig: SimRig) -> None:
        self.rig = rig
        self.t0_ns = 0
        self.tactile: list[tuple[float, np.ndarray]] = []
        self.frames: list[tuple[float, bytes, float]] = []
        self.events: list[tuple[float, str]] = []
        self.level: list[tuple[float, float, float]] = []
        self.phases: list[tuple[str, float]] = []

    def __call__(self, topic: str, log_ns: int, pub_ns: int, msg: Message) -> None:
        world = self.rig.world
        assert world is not None
        t = (log_ns - self.t0_ns) * 1e-9
        if topic == topics.TACTILE:
            self.tactile.append((t, np.array(msg.flux_ut)))
            self.level.append((t, world.volume_ml, world.level_mm))
        elif topic == topics.CAMERA:
            self.frames.append((t, bytes(msg.data), world.volume_ml))
        elif topic == topics.EVENTS and msg.kind != TrialEvent.PHASE:
            self.events.append((t, msg.text))


def run_trial_recorded(rig: SimRig, spec: TrialSpec) -> tuple[_TrialTrace, dict[str, Any]]:
    """One trial run by the recorder's protocol (:func:`recorder.protocol.run_trial`)."""
    rec = _TrialTrace(rig)
    rig.subscribe(rec)
    try:
        md = rig.begin_trial(spec)
        rec.t0_ns = md["start_time_ns"]
        result = run_trial(rig, spec, trial_info=md)
        rec.phases = list(result.phase_starts_s(rec.t0_ns).items())
        md["grip_force_n"] = result.grip_force_n
        rig.end_trial()
    finally:
        rig.unsubscribe(rec)
    return rec, md


def _shade_phases(ax: plt.Axes, rec: _TrialTrace) -> None:
    colours = {
        "close": "#f2e6d9",
        "lift": "#f9d6d5",
        "hold": "#e3eefa",
        "fill": "#dff2df",
        "release": "#eeeeee",
    }
    total_s = rec.phases[-1][1] - rec.phases[0][1]
    for i, ((name, t0), (_, t1)) in enumerate(zip(rec.phases, rec.phases[1:], strict=False)):
        if name in colours:
            ax.axvspan(t0, t1, color=colours[name], zorder=0)
            # labels of short phases alternate in height so that neighbours do not overlap
            raised = t1 - t0 < 0.08 * total_s and i % 2 == 0
            ax.text(
                0.5 * (t0 + t1),
                1.07 if raised else 1.0,
                name,
                transform=ax.get_xaxis_transform(),
                ha="center",
                va="bottom",
                fontsize=8,
            )


def plot_tactile(rec: _TrialTrace, title: str, path: Path) -> None:
    t = np.array([x[0] for x in rec.tactile])
    flux = np.stack([x[1] for x in rec.tactile])
    flux = flux - flux[t < dict(rec.phases)["close"]].mean(axis=0)
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for ax, idx, name in ((axes[0], BX, "Bx"), (axes[1], BZ, "Bz")):
        _shade_phases(ax, rec)
        for k, ch in enumerate(idx):
            ax.plot(t, flux[:, ch], lw=1.0, label=f"taxel {k}")
        ax.set_ylabel(f"{name} - pre-grasp (uT)")
        ax.grid(alpha=0.3)
    for te, _text in rec.events:
        for ax in axes:
            ax.axvline(te, color="red", lw=0.8, ls="--")
    axes[0].legend(ncol=5, fontsize=7, loc="upper left")
    axes[1].set_xlabel("simulated time (s)")
    fig.suptitle(title, y=0.995)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _decode(jpeg: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("not a JPEG image")
    return img


def level_row(jpeg: bytes, column: int) -> float | None:
    """Top of the dyed liquid in one image column: the first row from the top whose blue
    excess (B - R, mean over a 5-pixel-wide column) exceeds 40 digital numbers."""
    img = _decode(jpeg).astype(np.int16)
    strip = img[:, column - 2 : column + 3]
    excess = (strip[:, :, 0] - strip[:, :, 2]).mean(axis=1)
    rows = np.nonzero(excess > 40)[0]
    return float(rows[0]) if len(rows) else None


def plot_level(config: SimConfig, fill: _TrialTrace, path: Path) -> None:
    geo = CupGeometry.from_config(config.cup)
    fig, (ax, ax1, ax2) = plt.subplots(1, 3, figsize=(15, 4.5))
    volumes = np.linspace(0, 200, 201)
    k = geo.squeeze_stiffness_n_per_mm(config.cup.grasp_height_mm)
    free = geo.level_table(0.0, config.cup.grasp_height_mm)
    free_levels = np.array([level_mm(free, geo.z_grid, v) for v in volumes])
    ax.plot(volumes, free_levels, label="no grip")
    for force in (2.0, 4.0, 8.0, 12.0):
        table = geo.level_table(geo.squeeze_mm(force, k), config.cup.grasp_height_mm)
        levels = np.array([level_mm(table, geo.z_grid, v) for v in volumes])
        ax1.plot(volumes, levels - free_levels, label=f"grip {force:g} N")
    ax1.set_xlabel("volume (ml)")
    ax1.set_ylabel("level rise from the squeeze (mm)")
    ax1.set_title("grip force raises the level")
    ax1.grid(alpha=0.3)
    ax1.legend(fontsize=8)
    v = np.array([x[1] for x in fill.level])
    lv = np.array([x[2] for x in fill.level])
    ax.plot(v, lv, "k.", ms=3, label="fill trial (simulated)")
    ax.set_xlabel("volume (ml)")
    ax.set_ylabel("flat-surface level above the base (mm)")
    ax.set_title("level against volume")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    # level line measured in the fill trial's frames, against the simulator's volume
    column = config.camera.width // 2
    phases = dict(fill.phases)
    t0, t1 = phases["fill"] + 0.3, phases["release"]
    pts = [(vol, level_row(data, column)) for t, data, vol in fill.frames[::3] if t0 <= t <= t1]
    pts = [(a, b) for a, b in pts if b is not None]
    if pts:
        vv, rr = zip(*pts, strict=True)
        ax2.plot(vv, rr, ".", ms=4)
    ax2.invert_yaxis()
    ax2.set_xlabel("volume (ml)")
    ax2.set_ylabel("top of liquid in the image (row, px)")
    ax2.set_title("level line measured in the rendered frames")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_frames(rec: _TrialTrace, times: list[float], title: str, path: Path) -> None:
    frames = rec.frames
    fig, axes = plt.subplots(1, len(times), figsize=(3.2 * len(times), 2.9))
    for ax, t in zip(axes, times, strict=True):
        i = min(range(len(frames)), key=lambda j: abs(frames[j][0] - t))
        img = _decode(frames[i][1])
        ax.imshow(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        ax.set_title(f"t = {frames[i][0]:.1f} s, {frames[i][2]:.0f} ml", fontsize=9)
        ax.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "img"
    )
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rig = make_rig("sim")
    assert isinstance(rig, SimRig)
    config = rig.config
    with rig:
        static, md_s = run_trial_recorded(
            rig, TrialSpec(trial_id="plot-static", volume_ml=120.0, seed=args.seed)
        )
        fill, _ = run_trial_recorded(
            rig,
            TrialSpec(
                trial_id="plot-fill",
                scenario="fill",
                volume_ml=10.0,
                target_ml=140.0,
                flow_ml_s=6.0,
                hold_s=3.0,
                seed=args.seed + 1,
            ),
        )
    plot_tactile(
        static,
        f"static trial, 120 ml, grip {md_s['grip_force_n']:g} N (seed {args.seed})",
        args.out / "sim_static_tactile.png",
    )
    plot_tactile(
        fill,
        f"fill trial, 10 -> 140 ml at 6 ml/s (seed {args.seed + 1})",
        args.out / "sim_fill_tactile.png",
    )
    plot_level(config, fill, args.out / "sim_level_volume.png")
    ph = dict(static.phases)
    plot_frames(
        static,
        [0.2, ph["lift"] + 0.3, ph["hold"] + 2.0, ph["release"] + 0.3, ph["done"] - 0.05],
        "static trial",
        args.out / "sim_frames_static.png",
    )
    phf = dict(fill.phases)
    span = phf["hold"] - phf["fill"]
    plot_frames(
        fill,
        [phf["fill"] + f * span for f in (0.02, 0.25, 0.5, 0.75, 0.98)],
        "fill trial",
        args.out / "sim_frames_fill.png",
    )
    for name in sorted(p.name for p in args.out.glob("sim_*.png")):
        print(args.out / name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
