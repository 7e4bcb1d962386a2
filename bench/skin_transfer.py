"""A new skin unit, measured end to end: what a model trained on other skins reads on it, and
what fine-tuning on a few of its trials buys.

Everything goes through the commands a user runs (vt-record, vt-label, vt-train, vt-eval):

1. record the training sets: ``--static`` static trials of the default rig (its skin is
   ``sensor_seed`` 20260101), and ``--per-skin`` static trials of each of the ``--train-skins``;
2. train two tactile multi-task models (``cpu`` preset): on the default skin only, and on the
   default skin plus the other training skins (``--train-also``);
3. for each of the ``--new-skins`` (never trained on): record ``max(--trials) + --test`` static
   trials; score both models on the last ``--test`` as they are; then for each N of
   ``--trials``, fine-tune each model on the first N (``vt-train --finetune``, its wall time
   measured) and train one from scratch on the same N, and score all on the same ``--test``;
4. score the default-skin model on ``--test`` trials of the default rig on another seed: the
   training rig's MAE the others are compared with.

Prints markdown tables. ``--out`` holds everything (reused when present: delete it to start
over). About 25 minutes on 2 cores at the defaults.

    .venv/bin/python bench/skin_transfer.py --out /tmp/skins --seed 4000
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # bench/shift_and_safety.py

from bench.shift_and_safety import config, evaluate, fmt, label, record  # noqa: E402
from bench.shift_and_safety import train as train_tactile  # noqa: E402


def train(out: Path, dataset: Path, *extra: str | Path) -> tuple[Path, float | None]:
    """The run's tactile multi-task checkpoint (:func:`bench.shift_and_safety.train`) and the
    wall time it took (None when an earlier run is reused)."""
    reused = (out / "tactile-multi" / "model.ckpt").exists()
    t0 = time.perf_counter()
    ckpt = train_tactile(out, dataset, *extra)
    return ckpt, None if reused else time.perf_counter() - t0


def first(raw: Path, n: int, out: Path) -> Path:
    """A batch folder of links to ``raw``'s first ``n`` trial logs (``n < 0``: its last)."""
    if not out.exists():
        logs = sorted(raw.glob("trial_*.mcap"))
        out.mkdir(parents=True)
        for log in logs[:n] if n > 0 else logs[n:]:
            (out / log.name).symlink_to(log.resolve())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=4000)
    ap.add_argument("--static", type=int, default=110)
    ap.add_argument("--per-skin", type=int, default=30)
    ap.add_argument("--train-skins", type=int, nargs="+", default=[201, 202, 203, 204, 205])
    ap.add_argument("--new-skins", type=int, nargs="+", default=[2718, 9001, 16180])
    ap.add_argument("--trials", type=int, nargs="+", default=[2, 5, 10, 20])
    ap.add_argument("--test", type=int, default=20)
    a = ap.parse_args()
    w: Path = a.out
    w.mkdir(parents=True, exist_ok=True)
    s = a.seed
    record(w / "raw_static", "--trials", str(a.static), "--seed", str(s))
    static = label(w / "raw_static", w / "ds_static")
    others: list[str | Path] = []
    for skin in a.train_skins:
        rig = config(w, f"skin{skin}", f"[sim.skin]\nsensor_seed = {skin}\n")
        record(w / f"raw_skin{skin}", "--rig", "sim", "--config", rig, "--trials",
               str(a.per_skin), "--seed", str(s + skin))  # fmt: skip
        others += ["--train-also", label(w / f"raw_skin{skin}", w / f"ds_skin{skin}")]
    parents = {
        "default skin": train(w / "run_one_skin", static)[0],
        f"{1 + len(a.train_skins)} skins": train(w / "run_skins", static, *others)[0],
    }
    record(w / "raw_home", "--trials", str(a.test), "--seed", str(s + 1))
    home = label(w / "raw_home", w / "ds_home")
    print(f"## The training rig, other seed ({a.test} static trials)\n")
    print("| model | MAE ml | interval coverage | flagged |")
    print("|---|---:|---:|---:|")
    for name, ckpt in parents.items():
        r = evaluate(ckpt, home, w / f"eval_home_{name.replace(' ', '_')}.json")
        print(f"| {name} | {fmt(r['mae_ml'])} | {fmt(r['interval_coverage'], True)} | "
              f"{fmt(r['novel_fraction'], True)} |")  # fmt: skip
    rows: list[tuple[Any, ...]] = []
    for skin in a.new_skins:
        rig = config(w, f"new{skin}", f"[sim.skin]\nsensor_seed = {skin}\n")
        raw = w / f"raw_new{skin}"
        record(raw, "--rig", "sim", "--config", rig, "--trials", str(max(a.trials) + a.test),
               "--seed", str(s + 50 + skin))  # fmt: skip
        test = label(first(raw, -a.test, w / f"raw_new{skin}_test"), w / f"ds_new{skin}_test")
        for pname, ckpt in parents.items():
            tag = pname.replace(" ", "_")
            r = evaluate(ckpt, test, w / f"eval_new{skin}_{tag}.json")
            rows.append((skin, pname, "as trained", 0, r, None))
        for n in a.trials:
            ds = label(first(raw, n, w / f"raw_new{skin}_{n}"), w / f"ds_new{skin}_{n}")
            folds = str(min(3, n))
            for pname, parent in parents.items():
                tag = pname.replace(" ", "_")
                ckpt, took = train(w / f"run_ft{skin}_{tag}_{n}", ds, "--finetune", parent,
                                   "--folds", folds)  # fmt: skip
                r = evaluate(ckpt, test, w / f"eval_ft{skin}_{tag}_{n}.json")
                rows.append((skin, pname, "fine-tuned", n, r, took))
            ckpt, took = train(w / f"run_scratch{skin}_{n}", ds, "--folds", folds)
            r = evaluate(ckpt, test, w / f"eval_scratch{skin}_{n}.json")
            rows.append((skin, "-", "from scratch", n, r, took))
    print(f"\n## New skins ({a.test} static trials each, never trained on)\n")
    print("| skin (sensor_seed) | model | how | trials of the skin | MAE ml | "
          "interval coverage | flagged | wall s |")  # fmt: skip
    print("|---:|---|---|---:|---:|---:|---:|---:|")
    for skin, pname, how, n, r, took in rows:
        print(f"| {skin} | {pname} | {how} | {n} | {fmt(r['mae_ml'])} | "
              f"{fmt(r['interval_coverage'], True)} | {fmt(r['novel_fraction'], True)} | "
              f"{'' if took is None else f'{took:.0f}'} |")  # fmt: skip


if __name__ == "__main__":
    main()
