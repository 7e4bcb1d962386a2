"""Rig shifts, the novelty flag and the pour's guard, measured end to end on the simulated rig.

Everything goes through the commands a user runs (vt-record, vt-label, vt-train, vt-eval,
vt-fill), on seeds given on the command line, so that it can be run on seeds and skins the
project never used:

1. record the training set: ``--static`` static trials and ``--fills`` open-loop fills to 150 ml
   at 5 ml/s on the default rig (its skin is ``sensor_seed`` 20260101);
2. record 20 static trials of each shift: the training rig on another seed, two other skin
   units (``[sim.skin] sensor_seed``), a stiffer cup (``youngs_modulus_mpa`` +20 %), harsher
   nuisances (skin offsets and drift x2, friction -20 %);
3. train two tactile multi-task models (``cpu`` preset): on the static trials only, and on the
   static trials plus the fills (the README's recipe);
4. score each model on each shift with vt-eval: MAE, interval coverage, flagged share;
5. closed-loop fills with vt-fill (no camera, 5 ml/s): each model at 40 and 140 ml, the
   README-recipe model at 40, 80, 120 and 140 ml; then each ``[sim.faults]`` case in an 80 ml
   fill, and 80 ml fills with another skin.

Prints markdown tables. ``--out`` holds everything (reused when present: delete it to start
over). About 15 minutes on 2 cores.

    .venv/bin/python bench/shift_and_safety.py --out /tmp/shift --seed 1000
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

BIN = Path(sys.executable).parent
SKINS = (777, 4242)
SHIFTS: dict[str, str] = {
    "training rig, other seed": "",
    f"another skin (sensor_seed {SKINS[0]})": f"[sim.skin]\nsensor_seed = {SKINS[0]}\n",
    f"another skin (sensor_seed {SKINS[1]})": f"[sim.skin]\nsensor_seed = {SKINS[1]}\n",
    "stiffer cup (E +20 %)": "[sim.cup]\nyoungs_modulus_mpa = 1800.0\n",
    "harsher nuisances": "[sim.skin]\noffset_sd_ut = 16.0\ndrift_ut_per_sqrt_s = 0.6\n"
    "[sim.contact]\nmu_static = 0.72\nmu_kinetic = 0.56\n",
}
FAULTS: dict[str, str] = {
    "skin freeze at 4 s": "skin_freeze_after_s = 4.0\n",
    "skin silent at 4 s for 3 s": "skin_silent_after_s = 4.0\nskin_silent_s = 3.0\n",
    "skin glitch at 4 s": "skin_glitch_after_s = 4.0\n",
    "camera freeze at 4 s": "camera_freeze_after_s = 4.0\n",
}


def sh(*argv: str | Path, ok: tuple[int, ...] = (0,)) -> int:
    res = subprocess.run([str(a) for a in argv], check=False, capture_output=True, text=True)
    if res.returncode not in ok:
        sys.exit(f"failed ({res.returncode}): {' '.join(map(str, argv))}\n{res.stderr[-2000:]}")
    return res.returncode


def config(folder: Path, name: str, body: str) -> Path:
    path = folder / f"{name}.toml"
    path.write_text('[rig]\nkind = "sim"\n\n' + body)
    return path


def record(out: Path, *args: str | Path) -> None:
    if not out.exists():
        sh(BIN / "vt-record", "--out", out, "-q", *args)


def label(raw: Path, out: Path) -> Path:
    if not out.exists():
        sh(BIN / "vt-label", raw, "--out", out, "-q")
    return out


def train(out: Path, dataset: Path, *extra: str | Path) -> Path:
    ckpt = out / "tactile-multi" / "model.ckpt"
    if not ckpt.exists():
        sh(BIN / "vt-train", dataset, "--out", out, "--modality", "tactile", "--task", "multi",
           "-q", *extra)  # fmt: skip
    return ckpt


def evaluate(ckpt: Path, dataset: Path, out: Path) -> dict[str, Any]:
    if not out.exists():
        sh(BIN / "vt-eval", dataset, "--model", ckpt, "--json", out, "-q")
    return json.loads(out.read_text())


def fills(ckpt: Path, out: Path, target: float, seed: int, runs: int, rig: Path | None = None,
          ) -> list[dict[str, Any]]:  # fmt: skip
    summary = out.with_suffix(".json")
    if not summary.exists():
        extra = [] if rig is None else ["--config", rig]
        sh(BIN / "vt-fill", "--rig", "sim", *extra, "--model", ckpt, "--target-ml", str(target),
           "--runs", str(runs), "--flow-ml-s", "5", "--hold-s", "2", "--seed", str(seed),
           "--no-camera", "--threads", "1", "--out", out, "--json", summary, "-q",
           ok=(0, 1))  # fmt: skip
    return json.loads(summary.read_text())["runs_detail"]


def methods_table(w: Path, static: Path, n_shifts: int) -> None:
    """The novelty method beside the alternative (``zmax``): each calibrated on the same
    folds of the static-only training set, flag rates on each shift."""
    from training.data import load_dataset, tactile_inputs
    from training.folds import grouped_folds
    from training.novelty import Gaussian, calibrate, zmax
    from training.preprocess import normalise_tactile

    def inputs(root: Path) -> tuple[np.ndarray, Any]:
        p = load_dataset(root).pairs
        return tactile_inputs(p, None, "tared", grip=True), p

    raw, pairs = inputs(static)
    mean, std = raw.mean(axis=0), raw.std(axis=0) + 1e-6
    x = normalise_tactile(raw, mean, std).numpy()
    folds = grouped_folds(pairs.trial_id, pairs.volume_ml, k=3, seed=0)
    split = [(f.train, f.test) for f in folds]
    thresholds = {m: calibrate(x, split, method=m) for m in ("mahalanobis", "zmax")}
    gaussian = Gaussian.fit(x)
    print("\n## Novelty methods: flagged share of the stable frames (static-only inputs)\n")
    print("| rig the trials come from | mahalanobis | zmax |")
    print("|---|---:|---:|")
    for i, name in enumerate(list(SHIFTS)[:n_shifts]):
        r, _ = inputs(w / f"ds_shift{i}")
        z = normalise_tactile(r, mean, std).numpy()
        maha = float(np.mean(gaussian.score(z) > thresholds["mahalanobis"]))
        zm = float(np.mean(zmax(z) > thresholds["zmax"]))
        print(f"| {name} | {100 * maha:.0f} % | {100 * zm:.0f} % |")


def fmt(v: float | None, pct: bool = False) -> str:
    if v is None:
        return "n/a"
    return f"{100 * v:.0f} %" if pct else f"{v:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--static", type=int, default=110)
    ap.add_argument("--fills", type=int, default=12)
    ap.add_argument("--grip-fills", type=int, default=6, help="fills at each other grip")
    ap.add_argument("--held-out", type=int, default=20)
    ap.add_argument("--runs", type=int, default=5, help="closed-loop fills per target")
    a = ap.parse_args()
    w: Path = a.out
    w.mkdir(parents=True, exist_ok=True)
    s = a.seed
    record(w / "raw_static", "--trials", str(a.static), "--seed", str(s))
    record(w / "raw_fills", "--trials", str(a.fills), "--fill-to-ml", "150", "--flow-ml-s", "5",
           "--seed", str(s + 1))  # fmt: skip
    # the grips the grasp controller commands (0.6 and 1.6 x the simulated 4 N nominal)
    for grip in ("2.4", "6.4"):
        record(w / f"raw_grips/{grip}", "--trials", str(a.grip_fills), "--fill-to-ml", "150",
               "--flow-ml-s", "5", "--grip-force-n", grip, "--seed", str(s + 2 + (grip == "6.4")))  # fmt: skip
    static = label(w / "raw_static", w / "ds_static")
    fill_ds = label(w / "raw_fills", w / "ds_fills")
    grip_ds = label(w / "raw_grips", w / "ds_grips")
    models = {
        "static only": train(w / "run_static", static),
        "static + fills": train(w / "run_fills", static, "--train-also", fill_ds),
        "static + fills + grips": train(
            w / "run_grips", static, "--train-also", fill_ds, "--train-also", grip_ds
        ),
    }
    print(f"## Shifts ({a.held_out} static trials each, seed {s + 100}+)\n")
    print("| rig the trials come from | model | MAE ml | interval coverage | flagged |")
    print("|---|---|---:|---:|---:|")
    for i, (name, body) in enumerate(SHIFTS.items()):
        rig = config(w, f"shift{i}", body)
        raw = w / f"raw_shift{i}"
        record(raw, "--rig", "sim", "--config", rig, "--trials", str(a.held_out),
               "--seed", str(s + 100 + i))  # fmt: skip
        ds = label(raw, w / f"ds_shift{i}")
        for mname, ckpt in models.items():
            r = evaluate(ckpt, ds, w / f"eval_shift{i}_{mname.replace(' ', '_')}.json")
            print(f"| {name} | {mname} | {fmt(r['mae_ml'])} | "
                  f"{fmt(r['interval_coverage'], True)} | {fmt(r['novel_fraction'], True)} |")  # fmt: skip
    methods_table(w, static, len(SHIFTS))
    print(f"\n## Closed-loop fills at 5 ml/s, no camera ({a.runs} per target)\n")
    print("| model | target ml | fills | max over target ml | mean E ml | stopped by |")
    print("|---|---:|---:|---:|---:|---|")
    plan = {
        "static only": (40.0, 140.0),
        "static + fills": (40.0, 80.0, 120.0, 140.0),
        "static + fills + grips": (40.0, 80.0, 120.0, 140.0),
    }
    for mname, targets in plan.items():
        for target in targets:
            out = w / f"fill_{mname.replace(' ', '_').replace('+', 'and')}_{target:g}"
            runs = fills(models[mname], out, target, s + 200 + int(target), a.runs)
            over = max(r["final_ml"] - target for r in runs)
            e = sum(r["error_ml"] for r in runs) / len(runs)
            ways: dict[str, int] = {}
            for r in runs:
                ways[r["fill_stop"]] = ways.get(r["fill_stop"], 0) + 1
            print(f"| {mname} | {target:g} | {len(runs)} | {over:+.1f} | {e:.2f} | "
                  + ", ".join(f"{n} {k}" for k, n in sorted(ways.items())) + " |")  # fmt: skip
    print("\n## Faults in an 80 ml fill at 5 ml/s (static + fills + grips model, no camera)\n")
    print("| case | Vg ml | stopped by | reason |")
    print("|---|---:|---|---|")
    cases = {k: "[sim.faults]\n" + v for k, v in FAULTS.items() if "camera" not in k}
    cases[f"another skin (sensor_seed {SKINS[0]})"] = SHIFTS[list(SHIFTS)[1]]
    for i, (name, body) in enumerate(cases.items()):
        rig = config(w, f"fault{i}", body)
        runs = fills(models["static + fills + grips"], w / f"fault{i}", 80.0, s + 300 + i, 1, rig)
        r = runs[0]
        print(f"| {name} | {r['final_ml']:.1f} | {r['fill_stop']} | {r['reason'] or '-'} |")


if __name__ == "__main__":
    main()
