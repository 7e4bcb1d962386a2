"""What separates a fill's touch from a static grasp's at the same volume, on the simulated rig.

    .venv/bin/python bench/fill_vs_static.py --out /tmp/fill_vs_static --seed 1 --network

Every trial runs the protocol vt-record runs (``recorder.protocol.run_trial``) on a camera-free
``SimRig`` (its physics is the camera rig's, value for value; docs/simulation.md). The frames
are kept as vt-label keeps them: the stable window (``schemas.events``), tared by the
pre-contact baseline (``schemas.tactile``), the grip force as the mean of the gripper's
readings over the 0.5 s before each frame (``schemas.grip``).

1. **Touch at equal volume.** For each seed, static trials hold 40, 80, 120 and 140 ml for
   5 s (vt-record's default hold); an open-loop fill of the same seed (so the same grip error,
   contact offsets, friction and skin offsets) runs to 150 ml at 5 ml/s. At each volume the
   fill's frames whose true volume lies within 2 ml of it are set against the static trial's
   stable frames: the mean of the nine taxels' tared Bx (the carried weight) and Bz (the grip),
   the grip reading, and the pad's tangential load in the simulator (mN). Each value is the
   median over a window's frames (a read glitch moves one frame), then the mean over seeds.
   ``ml`` converts the Bx difference to volume with the seed's static Bx-per-ml slope. The same
   for rig variants that switch one candidate effect off by config, for static trials read 15
   to 20 s into a 20 s hold, and with every trial at the grasp controller's heavy grip.
2. **The grip.** What the grasp controller's heavy plan (1.6 x the nominal 4 N) does to the
   touch of a static trial, and a fill under the grasp controller (eq. 4.2 with its hysteresis,
   ``replay.controllers.GraspController``, fed the true volume) against a fill held at the
   heavy grip throughout.
3. **A static-trained estimate on fills.** The poly2-ridge reference (``training.reference``,
   the tared 27 channels and the grip force, the quadratic law that scores 2.0 ml on the static
   trials of docs/results.md) fitted on ``--train`` static trials at the nominal grip, then on
   those plus three constant-grip fills at each of the controller's grips (2.4, 4 and 6.4 N);
   its mean signed error during fills by true volume: open loop at 4 N, open loop at 6.4 N and
   under the grasp controller.
4. **The network, closed loop** (``--network``, through the commands): vt-record ``--train``
   static trials (with the camera, which vt-label pairs), vt-label, vt-train a tactile
   multi-task model (``cpu`` preset), then ``--runs`` vt-fill fills to 140 ml at 5 ml/s,
   camera-free, with the grasp controller and with ``--no-grasp`` (the same worlds).

Prints markdown tables and writes them to ``--out``/fill_vs_static.md (``--out`` also holds the
``--network`` recordings, reused when present). A few minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from recorder.protocol import FillController, command_gripper, run_trial  # noqa: E402
from replay.closed_loop import GRASP_SOURCE, GRIP_SPEED_M_S  # noqa: E402
from replay.controllers import GraspController, GraspPlans  # noqa: E402
from rigs.rig import Rig, TrialSpec  # noqa: E402
from rigs.sim import SimConfig, SimRig  # noqa: E402
from schemas.events import EventMark, phase_events, stable_mask, stable_window  # noqa: E402
from schemas.grip import GRIP_WINDOW_S, grip_window_means  # noqa: E402
from schemas.tactile import baseline_frames, contact_time_ns, pre_contact_baseline  # noqa: E402
from schemas.topics import EVENTS, GRIPPER_STATE, TACTILE  # noqa: E402
from training.reference import PenaltySearch, fit_reference  # noqa: E402

VOLUMES = (40.0, 80.0, 120.0, 140.0)
FILL_TO_ML = 150.0
FLOW_ML_S = 5.0
NOMINAL_N = 4.0
HEAVY_N = 6.4
LIGHT_N = 2.4
WINDOW_ML = 2.0
BINS = ((20.0, 60.0), (60.0, 100.0), (100.0, 130.0), (130.0, 150.0))


@dataclass
class Frames:
    """One trial's stable frames, as vt-label pairs them."""

    tared: np.ndarray
    """(n, 27) uT, minus the pre-contact baseline."""
    grip_n: np.ndarray
    volume_ml: np.ndarray
    phase: np.ndarray
    time_s: np.ndarray
    """Seconds after the first hold or fill phase began."""
    shear_mn: np.ndarray
    """The pad's tangential load in the simulator (its mechanics, not a sensor), mN."""


def record(rig: SimRig, spec: TrialSpec, controller: FillController | None = None) -> Frames:
    tactile: list[tuple[int, list[float], float, float, str]] = []
    grips: list[tuple[int, float]] = []
    events: list[EventMark] = []

    def sink(topic: str, t: int, _publish: int, msg: object) -> None:
        if topic == EVENTS:
            events.append(EventMark.of(t, msg))  # type: ignore[arg-type]
        elif topic == GRIPPER_STATE:
            grips.append((t, msg.force_n))  # type: ignore[attr-defined]
        elif topic == TACTILE:
            world = rig.world
            assert world is not None
            phase = next((p for tp, p in reversed(phase_events(events)) if tp <= t), "")
            tactile.append((t, list(msg.flux_ut), world.volume_ml, world.shear_n, phase))  # type: ignore[attr-defined]

    rig.subscribe(sink)
    try:
        info = rig.begin_trial(spec)
        run_trial(rig, spec, trial_info=info, fill_controller=controller)
        rig.end_trial()
    finally:
        rig.unsubscribe(sink)
    t = np.array([r[0] for r in tactile], dtype=np.int64)
    flux = np.array([r[1] for r in tactile])
    phases = np.array([r[4] for r in tactile], dtype=object)
    base = pre_contact_baseline(
        flux[baseline_frames(phases, t, contact_ns=contact_time_ns(phase_events(events)))]
    )
    window = stable_window(events)
    assert window is not None
    keep = stable_mask(window, t, phases)
    g = np.array(grips, dtype=np.float64)
    grip = grip_window_means(g[:, 0].astype(np.int64), g[:, 1], t, GRIP_WINDOW_S)
    return Frames(
        tared=(flux - base)[keep],
        grip_n=grip[keep],
        volume_ml=np.array([r[2] for r in tactile])[keep],
        phase=phases[keep],
        time_s=(t[keep] - window.start_ns) / 1e9 + 0.5,
        shear_mn=np.array([r[3] for r in tactile])[keep] * 1e3,
    )


def _touch(f: Frames, sel: np.ndarray) -> np.ndarray:
    """Median over the selected frames of (Bx, Bz, grip N, pad shear mN)."""
    cols = np.stack(
        [f.tared[:, 0::3].mean(1), f.tared[:, 2::3].mean(1), f.grip_n, f.shear_mn], axis=1
    )
    if not sel.any():
        raise RuntimeError("no frame in the window (a fill that stopped short?)")
    return np.median(cols[sel], axis=0)


def static_spec(seed: int, volume: float, grip: float | None, hold_s: float = 5.0) -> TrialSpec:
    return TrialSpec(
        f"s{seed}", "static", volume_ml=volume, grip_force_n=grip, hold_s=hold_s, seed=seed
    )


def fill_spec(seed: int, grip: float | None = None) -> TrialSpec:
    return TrialSpec(
        f"f{seed}", "fill", volume_ml=0.0, target_ml=FILL_TO_ML, flow_ml_s=FLOW_ML_S,
        grip_force_n=grip, hold_s=1.0, seed=seed,
    )  # fmt: skip


def grasp_controlled(rig: Rig) -> FillController:
    """Eq. 4.2 with hysteresis on the true volume (an exact estimate); the pump stops at the
    fill's target."""
    ctl = GraspController(plans=GraspPlans.around(NOMINAL_N))

    def step(rig_: Rig, t: int, _frame: object) -> bool:
        volume = rig_.ground_truth_ml()
        assert volume is not None
        plan = ctl.step(volume, time_ns=t)
        if plan is not None:
            command_gripper(
                rig_, position_m=0.0, speed_m_s=GRIP_SPEED_M_S, force_n=plan.force_n,
                source=GRASP_SOURCE, plan=plan.name,
            )  # fmt: skip
        return volume >= FILL_TO_ML

    return step


# -- 1. touch at equal volume --------------------------------------------------------------


@dataclass(frozen=True)
class RigCase:
    name: str
    config: SimConfig
    grip: float | None = None
    late: bool = False
    """Static trials held 20 s and read in their last 5 s."""


def rig_cases() -> list[RigCase]:
    base = SimConfig()
    rep = dataclasses.replace
    return [
        RigCase("default", base),
        RigCase("static read 15-20 s into the hold", base, late=True),
        RigCase("`skin.creep_fraction = 0`", rep(base, skin=rep(base.skin, creep_fraction=0.0))),
        RigCase(
            "`liquid.jet_disturbance_frac = 0`",
            rep(base, liquid=rep(base.liquid, jet_disturbance_frac=0.0)),
        ),
        RigCase(f"every trial at {HEAVY_N} N", base, grip=HEAVY_N),
    ]


def touch_table(seeds: list[int]) -> list[str]:
    lines = [
        "| rig | volume ml | fill - static: Bx uT | Bz uT | grip N | pad shear mN | Bx as ml |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for v in rig_cases():
        rig = SimRig(v.config, camera=False)
        diffs: dict[float, list[np.ndarray]] = {vol: [] for vol in VOLUMES}
        with rig:
            for seed in seeds:
                fill = record(rig, fill_spec(seed, v.grip))
                static = {}
                for vol in VOLUMES:
                    f = record(rig, static_spec(seed, vol, v.grip, 20.0 if v.late else 5.0))
                    sel = f.time_s >= 15.0 if v.late else np.ones(len(f.time_s), bool)
                    static[vol] = _touch(f, sel)
                slope = np.polyfit(VOLUMES, [static[vol][0] for vol in VOLUMES], 1)[0]
                for vol in VOLUMES:
                    sel = (fill.phase == "fill") & (np.abs(fill.volume_ml - vol) <= WINDOW_ML)
                    d = _touch(fill, sel) - static[vol]
                    diffs[vol].append(np.append(d, d[0] / slope))
        for vol in VOLUMES:
            m = np.mean(diffs[vol], axis=0)
            lines.append(
                f"| {v.name} | {vol:.0f} | {m[0]:+.2f} | {m[1]:+.2f} | {m[2]:+.3f} | "
                f"{m[3]:+.1f} | {m[4]:+.1f} |"
            )
        print(f"  {v.name}: done", file=sys.stderr, flush=True)
    return lines


# -- 2. the grip ---------------------------------------------------------------------------


def grip_table(seeds: list[int]) -> list[str]:
    rig = SimRig(SimConfig(), camera=False)
    heavy: dict[float, list[np.ndarray]] = {vol: [] for vol in (120.0, 140.0)}
    ctl: dict[float, list[np.ndarray]] = {vol: [] for vol in (120.0, 140.0)}
    with rig:
        for seed in seeds:
            fh = record(rig, fill_spec(seed, HEAVY_N))
            fc = record(rig, fill_spec(seed), grasp_controlled(rig))
            for vol in heavy:
                s4 = record(rig, static_spec(seed, vol, None))
                s6 = record(rig, static_spec(seed, vol, HEAVY_N))
                every = np.ones(len(s4.time_s), bool)
                heavy[vol].append(_touch(s6, np.ones(len(s6.time_s), bool)) - _touch(s4, every))
                a, b = (
                    _touch(f, (f.phase == "fill") & (np.abs(f.volume_ml - vol) <= WINDOW_ML))
                    for f in (fc, fh)
                )
                ctl[vol].append(a - b)
    lines = [
        "| comparison | volume ml | Bx uT | Bz uT | grip N | pad shear mN |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, table in (
        (f"static at {HEAVY_N} N - static at {NOMINAL_N:g} N", heavy),
        (f"fill under the grasp controller - fill at {HEAVY_N} N", ctl),
    ):
        for vol, rows in table.items():
            m = np.mean(rows, axis=0)
            lines.append(
                f"| {name} | {vol:.0f} | {m[0]:+.2f} | {m[1]:+.2f} | {m[2]:+.3f} | {m[3]:+.1f} |"
            )
    return lines


# -- 3. a static-trained estimate on fills ----------------------------------------------------


def _features(f: Frames) -> np.ndarray:
    return np.concatenate([f.tared, f.grip_n[:, None]], axis=1)


def estimate_table(seed: int, n_train: int, seeds: list[int]) -> list[str]:
    rig = SimRig(SimConfig(), camera=False)
    with rig:
        parts: list[tuple[int, Frames]] = []
        for s in range(seed + 1000, seed + 1000 + n_train):
            parts.append((s, record(rig, TrialSpec(f"t{s}", "static", hold_s=5.0, seed=s))))
        n_static = len(parts)
        for i, grip in enumerate((LIGHT_N, None, HEAVY_N)):
            for s in range(seed + 2000 + 10 * i, seed + 2003 + 10 * i):
                parts.append((s, record(rig, fill_spec(s, grip))))
        search = PenaltySearch(max_volume_ml=FILL_TO_ML)

        def fit(ps: list[tuple[int, Frames]]) -> Callable[[np.ndarray], np.ndarray]:
            x = np.vstack([_features(f) for _, f in ps])
            y = np.concatenate([f.volume_ml for _, f in ps])
            groups = np.concatenate([np.full(len(f.volume_ml), s) for s, f in ps])
            return fit_reference("poly2-ridge", x, y, groups, search)[0].predict

        models = {
            f"{n_train} static": fit(parts[:n_static]),
            f"{n_train} static + 9 fills at 2.4/4/6.4 N": fit(parts),
        }
        tests: dict[str, list[Frames]] = {
            f"open loop, {NOMINAL_N:g} N": [record(rig, fill_spec(s)) for s in seeds],
            f"open loop, {HEAVY_N} N": [record(rig, fill_spec(s, HEAVY_N)) for s in seeds],
            "grasp controller": [record(rig, fill_spec(s), grasp_controlled(rig)) for s in seeds],
        }
    head = " | ".join(f"{lo:.0f}-{hi:.0f} ml" for lo, hi in BINS)
    lines = [f"| trained on | fills | {head} |", "|---|---|" + "---:|" * len(BINS)]
    for mname, predict in models.items():
        for tname, fills in tests.items():
            cells = []
            for lo, hi in BINS:
                errs = []
                for f in fills:
                    sel = (f.phase == "fill") & (f.volume_ml >= lo) & (f.volume_ml < hi)
                    errs.append(float(np.mean(predict(_features(f)[sel]) - f.volume_ml[sel])))
                cells.append(f"{np.mean(errs):+.1f}")
            lines.append(f"| {mname} | {tname} | " + " | ".join(cells) + " |")
    return lines


# -- 4. the network, closed loop --------------------------------------------------------------


def _sh(*argv: str | Path | float, ok: tuple[int, ...] = (0,)) -> None:
    res = subprocess.run([str(a) for a in argv], check=False, capture_output=True, text=True)
    if res.returncode not in ok:
        sys.exit(f"failed ({res.returncode}): {' '.join(map(str, argv))}\n{res.stderr[-2000:]}")


def network_table(w: Path, seed: int, n_train: int, runs: int) -> list[str]:
    bin_ = Path(sys.executable).parent
    raw, ds, run = w / "raw_static", w / "ds_static", w / "run_static"
    if not raw.exists():
        _sh(bin_ / "vt-record", "--out", raw, "--trials", n_train, "--seed", seed + 3000, "-q")
    if not ds.exists():
        _sh(bin_ / "vt-label", raw, "--out", ds, "-q")
    ckpt = run / "tactile-multi" / "model.ckpt"
    if not ckpt.exists():
        _sh(bin_ / "vt-train", ds, "--out", run, "--modality", "tactile", "--task", "multi", "-q")
    lines = [
        "| grasp controller | fills | stopped by | final - target ml, mean (range) |",
        "|---|---:|---|---:|",
    ]
    for grasp in (True, False):
        out = w / ("fill140_grasp" if grasp else "fill140_nograsp")
        summary = out.with_suffix(".json")
        if not summary.exists():
            _sh(bin_ / "vt-fill", "--rig", "sim", "--model", ckpt, "--target-ml", "140",
                "--runs", runs, "--flow-ml-s", FLOW_ML_S, "--hold-s", "2", "--seed", seed + 4000,
                "--no-camera", "--threads", "1", *([] if grasp else ["--no-grasp"]),
                "--out", out, "--json", summary, "-q", ok=(0, 1))  # fmt: skip
        detail = json.loads(summary.read_text())["runs_detail"]
        over = [r["final_ml"] - r["target_ml"] for r in detail]
        ways: dict[str, int] = {}
        for r in detail:
            ways[r["fill_stop"]] = ways.get(r["fill_stop"], 0) + 1
        stops = ", ".join(f"{n} {k}" for k, n in sorted(ways.items()))
        lines.append(
            f"| {'on' if grasp else 'off (`--no-grasp`)'} | {len(detail)} | {stops} | "
            f"{np.mean(over):+.1f} ({min(over):+.1f} to {max(over):+.1f}) |"
        )
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for fill_vs_static.md")
    ap.add_argument("--seed", type=int, default=1, help="first trial seed")
    ap.add_argument("--seeds", type=int, default=4, help="seeds per comparison")
    ap.add_argument("--train", type=int, default=40, help="static trials the models train on")
    ap.add_argument("--network", action="store_true", help="also train the network, run vt-fill")
    ap.add_argument("--runs", type=int, default=3, help="vt-fill fills per case (--network)")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(a.seed, a.seed + a.seeds))
    text = [
        f"Made by `bench/fill_vs_static.py --seed {a.seed} --seeds {a.seeds} --train {a.train}"
        + (f" --network --runs {a.runs}`." if a.network else "`."),
        "",
        f"### Touch of a fill minus a static grasp of the same seed and volume ({a.seeds} seeds)",
        "",
        *touch_table(seeds),
        "",
        f"### The grip ({a.seeds} seeds)",
        "",
        *grip_table(seeds),
        "",
        f"### poly2-ridge's mean signed error during fills, ml ({a.seeds} fills each, seeds "
        f"{seeds[0]}-{seeds[-1]})",
        "",
        *estimate_table(a.seed, a.train, seeds),
    ]
    if a.network:
        text += [
            "",
            f"### A tactile multi-task network trained on {a.train} static trials: vt-fill to "
            f"140 ml at {FLOW_ML_S:g} ml/s ({a.runs} fills each, the same worlds)",
            "",
            *network_table(a.out, a.seed, a.train, a.runs),
        ]
    out = "\n".join(text) + "\n"
    print(out)
    (a.out / "fill_vs_static.md").write_text(out)


if __name__ == "__main__":
    main()
