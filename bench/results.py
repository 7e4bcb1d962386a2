"""``make results``: regenerate docs/results.md on the simulated rig, from scratch.

Stages, each one command a user can run (printed as it starts, and written into the page):

1. record 110 static trials (seed 11) and label them: the Table 1 dataset;
2. Table 1: ``vt-train`` with the ``cpu`` preset, all 9 cells, ``--tactile all`` (tared and
   raw), 3 grouped folds; and the paper's FC 27 tactile branch on the raw input, for
   comparison (a preset file: ``cpu`` with ``tactile_branch = "fc"``, no grip force input);
3. record open-loop fill trials to 150 ml at 5 and at 15 ml/s, label them with the static
   trials into one dataset, and train the closed-loop models on it (tactile-only, tared and
   raw; fused, tared), with all-data models and their split-conformal intervals; and label
   the fills alone, for Table 1 again with them trained on in every fold and never held out
   (``vt-train --train-also``; the Table 1 lane waits for the recordings, and run alone
   with ``--lane table1`` stops there until the closed-loop lane has made them);
4. Table 2 and the grasp-adjustment rates: ``bench/table2.py`` on those models; and Table 2's
   cells at the first flow again with the pump controller alone (``--no-grasp-controller``: no
   grip change during a fill), what the grasp controller's grip changes cost;
5. docs/results.md: the blocks between ``<!-- NAME -->`` and ``<!-- /NAME -->`` are replaced
   by what was measured (commands, tables, wall times, the machine); the prose outside them is
   kept as it is.

It resumes: a stage whose output exists and was made by the same command is skipped, and an
interrupted stage continues where its command stopped (vt-record --resume, vt-train and
table2.py --resume pick up their own partial output). A stage whose output was made before a
stage it reads ran again (a recording extended with more trials, say), or a training stage
whose run was trained with another preset than its ``--preset`` resolves to now, stops the run
with the folder to move away: nothing made is removed. The two Table 2 stages run as two processes each,
one per core, sharing their output folder (``bench/table2.py --cells``, the cells split by
their expected time). Wall times are summed over every invocation of a stage, from the
invocation that started its output. Output under ``runs/results/`` (``--out``). ``--estimate`` prints the plan and its
estimated wall time and exits; ``--size tiny`` runs every stage as small as still works (a
check of the chain, a few minutes; it writes its page to OUT/results.md, not to docs/).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # bench/table2_*.py, bench/results_*.py

from bench import table2_plan as table2  # noqa: E402
from bench.results_page import (  # noqa: E402
    closed_loop_block,
    fill_page,
    hms,
    machine,
    read_json,
    table1_block,
    table1_fills_block,
    times_block,
)
from bench.results_plan import (  # noqa: E402
    CLOSED_LOOP,
    GRASP_GRIPS_N,
    INTERVAL_VARIANTS,
    LEAD_VARIANTS,
    SEED,
    SIZES,
    TABLE1_STAGES,
    TABLE2_STAGES,
    Size,
    grip_fill_trials,
    needs,
    split_cells,
)
from bench.results_stages import PYTHON, Paths, Stages, git_commit, run_lanes  # noqa: E402
from bench.table2 import parse_args as table2_args  # noqa: E402
from bench.table2 import plan_of  # noqa: E402
from bench.table2_tables import render_fills, render_grasp  # noqa: E402

DOC = ROOT / "docs" / "results.md"


FC27_PRESET = """# The paper's tactile branch (FC 27 + ReLU on the skin's 27 values, no grip force) with the
# rest of the cpu preset, for Table 1's comparison column (written by bench/results.py).
base = "cpu"
tactile_branch = "fc"
grip_force_input = false
"""
# Cost model for the printed estimate, from the 2-core machine: recording and labelling from
# `make demo` (README: 40 static trials 27 s, label 10 s), training from its training stage and
# the Table 1 run of docs/results.md's earlier version (about 48 images/s through a model with
# an image branch at 64 px, folds and all-data models together), fills from table2.py's model.
RECORD_STATIC_S = 0.7
"""Wall seconds per static trial (5 s hold, camera)."""
RECORD_FILL_SIM_PER_WALL = 15.0
LABEL_S_PER_SIM_S = 0.025
IMAGES_PER_S = 48.0
TACTILE_FOLD_S = 10.0
"""A tactile-only model's fold or all-data model (every frame, seconds)."""
MODEL_OVERHEAD_S = 4.0
"""Per fold or all-data model of an image model: building it, evaluating, writing."""
PROCESS_S = 8.0
"""Per command: starting Python, importing torch, loading the dataset or the checkpoints."""
TRIAL_SIM_S = 5.5
"""Simulated seconds of a trial besides its hold or fill (approach, close, lift, release)."""
FRAMES_PER_TRIAL = 8
EPOCHS = 8


def _rel(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def commands(size: Size, p: Paths) -> list[tuple[str, list[str], Path]]:
    """``(stage, argv, what it produces)`` in order; paths relative to the repository."""
    hold = [] if size.hold_s is None else ["--hold-s", f"{size.hold_s:g}"]
    epochs = [] if size.epochs is None else ["--epochs", str(size.epochs)]
    # two lanes run side by side (Table 1; the closed loop), one core each
    folds = ["--folds", str(size.folds), "--seed", str(SEED), "--threads", "1", *epochs]
    train = ["--preset", "cpu", *folds]
    # both Table 2 stages fill with the same closed-loop models (the fused run also holds the
    # tactile model it is made of, so each variant names its run)
    table2_models = [PYTHON, "bench/table2.py", "--run", f"tactile-multi={_rel(p.cl_tactile)}",
                     "--run", f"fused-multi={_rel(p.cl_fused)}"]  # fmt: skip
    out: list[tuple[str, list[str], Path]] = [
        (
            "record-static",
            ["vt-record", "--rig", "sim", "--trials", str(size.static_trials), "--seed",
             str(size.static_seed), "--out", _rel(p.static_raw), *hold, "--resume", "-q"],
            p.static_raw,
        ),
        (
            "label-static",
            ["vt-label", _rel(p.static_raw), "--out", _rel(p.static_dataset), "--jobs",
             "2", "-q"],
            p.static_dataset / "manifest.json",
        ),
        (
            "train-table1",
            ["vt-train", _rel(p.static_dataset), "--out", _rel(p.table1), *train,
             "--task", size.tasks, "--tactile", "tared", "--no-final"],
            p.table1 / "metrics.json",
        ),
        (
            "train-table1-raw",
            ["vt-train", _rel(p.static_dataset), "--out", _rel(p.table1_raw), *train,
             "--modality", "tactile", "--task", size.tasks, "--tactile", "raw", "--no-final"],
            p.table1_raw / "metrics.json",
        ),
        (
            "train-fc27",
            ["vt-train", _rel(p.static_dataset), "--out", _rel(p.fc27),
             "--preset", _rel(p.fc27_preset), *folds, "--modality", "tactile", "--task",
             size.tasks, "--tactile", "raw", "--no-final"],
            p.fc27 / "metrics.json",
        ),
    ]  # fmt: skip
    for flow, seed in zip(size.fill_flows, size.fill_seeds, strict=True):
        # fmt: off
        argv = ["vt-record", "--rig", "sim", "--trials", str(size.fill_trials), "--fill-to-ml",
                f"{size.fill_to_ml:g}", "--flow-ml-s", f"{flow:g}", "--seed", str(seed), "--out",
                _rel(p.fill_raw(flow)), *hold, "--resume", "-q"]
        # fmt: on
        out.append((f"record-fill{flow:g}", argv, p.fill_raw(flow)))
    # and at the grasp controller's light and heavy grips: a model that has seen only the
    # nominal grip misreads the skin once the controller raises the grip above 100 ml
    for k, grip in enumerate(GRASP_GRIPS_N):
        for flow, seed in zip(size.fill_flows, size.fill_seeds, strict=True):
            # fmt: off
            argv = ["vt-record", "--rig", "sim", "--trials", str(grip_fill_trials(size)),
                    "--fill-to-ml", f"{size.fill_to_ml:g}", "--flow-ml-s", f"{flow:g}", "--grip-force-n",
                    f"{grip:g}", "--seed", str(seed + 10 * (k + 1)), "--out",
                    _rel(p.fill_raw(flow, grip)), *hold, "--resume", "-q"]
            # fmt: on
            out.append((f"record-fill{flow:g}-grip{grip:g}", argv, p.fill_raw(flow, grip)))
    fill_folders = [
        *(_rel(p.fill_raw(f)) for f in size.fill_flows),
        *(_rel(p.fill_raw(f, g)) for g in GRASP_GRIPS_N for f in size.fill_flows),
    ]
    out += [
        # Table 1 again, every fold also trained on the fills (never held out): more grasps
        (
            "label-fills",
            ["vt-label", *fill_folders, "--out", _rel(p.fills_dataset), "--jobs", "2", "-q"],
            p.fills_dataset / "manifest.json",
        ),
        (
            "train-table1-fills",
            ["vt-train", _rel(p.static_dataset), "--train-also", _rel(p.fills_dataset), "--out",
             _rel(p.table1_fills), *train, "--task", size.tasks, "--tactile", "tared",
             "--no-final"],
            p.table1_fills / "metrics.json",
        ),
        (
            "label-closed-loop",
            ["vt-label", _rel(p.static_raw), *fill_folders, "--out", _rel(p.cl_dataset),
             "--jobs", "2", "-q"],
            p.cl_dataset / "manifest.json",
        ),
        (
            "train-closed-loop-tactile",
            ["vt-train", _rel(p.cl_dataset), "--out", _rel(p.cl_tactile), *train,
             "--modality", "tactile", "--task", "multi", "--tactile", "all"],
            p.cl_tactile / "metrics.json",
        ),
        (
            "train-closed-loop-fused",
            ["vt-train", _rel(p.cl_dataset), "--out", _rel(p.cl_fused), *train,
             "--modality", "fused", "--task", "multi", "--tactile", "tared"],
            p.cl_fused / "metrics.json",
        ),
        (
            "table2",
            [*table2_models, "--out", _rel(p.table2), "--variants", ",".join(CLOSED_LOOP),
             "--interval", ",".join(INTERVAL_VARIANTS), "--lead", ",".join(LEAD_VARIANTS),
             "--runs", str(size.runs),
             "--runs-tactile", str(size.runs_tactile), "--grasp-runs", str(size.grasp_runs),
             "--targets", ",".join(f"{t:g}" for t in size.targets),
             "--flows", ",".join(f"{f:g}" for f in size.flows),
             "--grasp-targets", ",".join(f"{t:g}" for t in size.grasp_targets),
             "--grasp-variant", "tactile-multi", "--threads", "1", "--resume"],
            p.table2 / "table2.json",
        ),
        (
            # the paper's flow with the pump controller alone: what the grip changes cost
            "table2-nograsp",
            [*table2_models, "--out", _rel(p.table2_nograsp),
             "--variants", ",".join(CLOSED_LOOP), "--runs", str(size.runs),
             "--runs-tactile", str(size.runs_tactile),
             "--targets", ",".join(f"{t:g}" for t in size.targets),
             "--flows", f"{size.flows[0]:g}", "--grasp-variant", "", "--threads", "1",
             "--no-grasp-controller", "--resume"],
            p.table2_nograsp / "table2.json",
        ),
    ]  # fmt: skip
    return out


# -- the estimate --------------------------------------------------------------------------------


def estimate(size: Size) -> dict[str, float]:
    """Expected wall seconds per stage on the 2-core machine (the cost model above)."""
    hold = 5.0 if size.hold_s is None else size.hold_s
    n_static = size.static_trials
    per_flow = size.fill_trials + len(GRASP_GRIPS_N) * grip_fill_trials(size)
    n_fill = per_flow * len(size.fill_flows)
    fill_sim = [TRIAL_SIM_S + size.fill_to_ml / f + hold for f in size.fill_flows]
    static_sim = n_static * (TRIAL_SIM_S + hold)
    all_fill_sim = per_flow * sum(fill_sim)
    epochs = EPOCHS if size.epochs is None else size.epochs
    k = size.folds
    tasks = 3 if size.tasks == "all" else 1

    def image_variant(trials: int, final: bool, train_only: int = 0) -> float:
        per_fold = epochs * FRAMES_PER_TRIAL * (trials * (k - 1) / k + train_only)
        images = k * per_fold + (epochs * FRAMES_PER_TRIAL * trials if final else 0)
        return images / IMAGES_PER_S + (k + final) * MODEL_OVERHEAD_S

    n_cl = n_static + n_fill
    out = {
        "record-static": RECORD_STATIC_S * n_static * (TRIAL_SIM_S + hold) / (TRIAL_SIM_S + 5),
        "label-static": LABEL_S_PER_SIM_S * static_sim,
        # vision (an image model per task), fused classification (trained concatenated; the
        # cpu preset's fused regression and multi-task models are made of the other rows),
        # tactile; then tactile on the raw input
        "train-table1": (tasks + (1 if tasks == 3 else 0)) * image_variant(n_static, False)
        + tasks * k * TACTILE_FOLD_S,
        "train-table1-raw": tasks * k * TACTILE_FOLD_S,
        "train-fc27": tasks * k * TACTILE_FOLD_S,
    }
    for flow, sim in zip(size.fill_flows, fill_sim, strict=True):
        out[f"record-fill{flow:g}"] = size.fill_trials * sim / RECORD_FILL_SIM_PER_WALL
        for grip in GRASP_GRIPS_N:
            n = grip_fill_trials(size)
            out[f"record-fill{flow:g}-grip{grip:g}"] = n * sim / RECORD_FILL_SIM_PER_WALL
    out["label-fills"] = LABEL_S_PER_SIM_S * all_fill_sim
    image_models = tasks + (1 if tasks == 3 else 0)
    out["train-table1-fills"] = image_models * image_variant(n_static, False, n_fill) + (
        tasks * k * TACTILE_FOLD_S * (n_static + n_fill) / n_static
    )
    out["label-closed-loop"] = LABEL_S_PER_SIM_S * (static_sim + all_fill_sim)
    out["train-closed-loop-tactile"] = 2 * (k + 1) * TACTILE_FOLD_S
    # the fused model is its vision-only and tactile-only parts, trained here, composed
    out["train-closed-loop-fused"] = image_variant(n_cl, True) + (k + 1) * TACTILE_FOLD_S
    for name, (cells, _) in table2_plans(commands(size, Paths(ROOT / "runs" / "results"))).items():
        out[name] = table2.estimate_wall_s(cells, 1.0)
    return {name: seconds + PROCESS_S for name, seconds in out.items()}


def wall_estimate(size: Size) -> dict[str, float]:
    """:func:`estimate` as each stage runs: a Table 2 stage's wall time is that of its longer
    part (its cells split over two processes, :func:`split_cells`), then the render."""
    out = estimate(size)
    for name, (cells, _) in table2_plans(commands(size, Paths(ROOT / "runs" / "results"))).items():
        by_name = {c.name: c for c in cells}
        parts = [sum(by_name[n].expected_wall_s(1.0) for n in part) for part in split_cells(cells)]
        out[name] = max(parts, default=0.0) + 2 * PROCESS_S
    return out


def table2_plans(
    plan: list[tuple[str, list[str], Path]],
) -> dict[str, tuple[list[table2.Cell], Path]]:
    """Each Table 2 stage's cells and the file its first process writes before a second may
    share its folder, as ``bench/table2.py`` reads them from the stage's own command."""
    out: dict[str, tuple[list[table2.Cell], Path]] = {}
    for name, argv, _ in plan:
        if name in TABLE2_STAGES:
            args = table2_args(argv[2:])
            out[name] = (plan_of(args), ROOT / args.out / "settings.json")
    return out


# -- the page ------------------------------------------------------------------------------------


def blocks(size: Size, p: Paths, stages: Stages, started: dict[str, Any]) -> dict[str, str]:
    """The generated blocks of the page, by marker name."""
    metrics = read_json(p.table1 / "metrics.json")
    raw = read_json(p.table1_raw / "metrics.json")
    for row, cells in raw["rows"].items():  # the raw input's touch-only cells, run on their own
        if cells.get("tactile"):
            metrics["rows"].setdefault(row, {})["tactile-raw"] = cells["tactile"]
    for kind, by_mode in (raw.get("references") or {}).items():
        metrics.setdefault("references", {}).setdefault(kind, {}).update(by_mode)
    fc27 = read_json(p.fc27 / "metrics.json")
    manifest = read_json(p.static_dataset / "manifest.json")
    cl_manifest = read_json(p.cl_dataset / "manifest.json")
    cl_runs = [read_json(p.cl_tactile / "metrics.json"), read_json(p.cl_fused / "metrics.json")]
    record = read_json(p.table2 / "table2.json")
    alone = read_json(p.table2_nograsp / "table2.json")
    cmds = "\n".join(shlex.join(a) for _, a, _ in commands(size, p))
    now = os.getloadavg()
    load_now = " / ".join(f"{v:.1f}" for v in now)
    busy = max(now[2], started["load_15"]) > (os.cpu_count() or 1)
    loads = [
        f"Load average (1 / 5 / 15 min) when this invocation started: {started['load']}; when "
        f"the page was written: {load_now}"
        + (" (above the core count: other work shared the machine)." if busy else ".")
    ]
    return {
        "setup": "\n".join(
            [
                f"Generated by `make results` (bench/results.py, size `{started['size']}`) on "
                f"{time.strftime('%Y-%m-%d')}, the page written by the code at commit "
                f'{git_commit()}; the code each stage ran is in the wall-time table ("Wall '
                'time", below).',
                "",
                "Machine: " + machine()[0] + ".",
            ]
        ),
        "commands": "```bash\n" + cmds + "\n```",
        "table1": "\n".join(
            [
                f"{len(manifest['trials'])} static trials, {manifest['n_pairs']} image/tactile "
                f"pairs, {manifest['n_classes']} classes of 10 ml.",
                "",
                *table1_block(metrics, fc27),
            ]
        ),
        "table1-fills": "\n".join(
            table1_fills_block(
                read_json(p.table1_fills / "metrics.json"),
                metrics,
                read_json(p.fills_dataset / "manifest.json"),
            )
        ),
        "closed-loop-models": "\n".join(closed_loop_block(cl_runs, cl_manifest)),
        "table2": "\n".join(render_fills(record)),
        "table2-nograsp": "\n".join(render_fills(alone)),
        "grasp": "\n".join(render_grasp(record)),
        "times": "\n".join(
            times_block(
                stages.times,
                wall_estimate(size),
                loads,
                {n: stages.commit_of(n) for n in stages.times},
            )
        ),
    }


# -- main ----------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--out", type=Path, default=None, help="default runs/results[-SIZE]")
    ap.add_argument(
        "--size", choices=sorted(SIZES), default="full", help="full (default) or tiny (a check)"
    )
    ap.add_argument("--doc", type=Path, default=None, help="page to fill (default docs/results.md)")
    ap.add_argument("--estimate", action="store_true", help="print the plan and time, and exit")
    ap.add_argument(
        "--lane",
        choices=("table1", "closed-loop"),
        default=None,
        help="run one lane only (another invocation runs the other; table1's fills stages need "
        "the closed-loop lane's recordings; the page is written when every stage is done)",
    )
    args = ap.parse_args(argv)
    size = SIZES[args.size]
    out = args.out or ROOT / "runs" / ("results" if args.size == "full" else f"results-{args.size}")
    doc = args.doc or (DOC if args.size == "full" else out / "results.md")
    p = Paths(out)
    expected = estimate(size)
    walls = wall_estimate(size)  # a Table 2 stage as its two processes take it
    plan = commands(size, p)
    print(f"[results] plan ({args.size}), output under {_rel(out)}:", flush=True)
    for name, argv_, _ in plan:
        print(f"  {name:<26} ~{hms(walls[name]):>12}  {shlex.join(argv_)}", flush=True)
    # Table 1 beside the closed loop's recording and training; then the Table 2 stages on
    # both cores
    table1_s = sum(expected[n] for n in expected if n in TABLE1_STAGES)
    split_s = sum(expected[n] for n in expected if n in TABLE2_STAGES)
    rest_s = sum(expected.values()) - table1_s - split_s
    lanes_s = max(table1_s, rest_s + split_s / 2, (table1_s + rest_s + split_s) / 2)
    print(
        f"[results] estimated wall time on 2 cores: {hms(sum(expected.values()))} of work, about {hms(lanes_s)} with the two lanes side by side",
        flush=True,
    )
    if args.estimate:
        return 0
    out.mkdir(parents=True, exist_ok=True)
    p.fc27_preset.parent.mkdir(parents=True, exist_ok=True)
    if not p.fc27_preset.is_file() or p.fc27_preset.read_text("utf-8") != FC27_PRESET:
        p.fc27_preset.write_text(FC27_PRESET, "utf-8")
    load = os.getloadavg()
    started = {
        "size": args.size,
        "load": " / ".join(f"{v:.1f}" for v in load),
        "load_15": load[2],
    }
    stages = Stages(out)
    # the static recording feeds both lanes; then Table 1 and the closed loop run side by side
    first = [s for s in plan if s[0] == "record-static"]
    lanes = [
        [s for s in plan if s[0] in TABLE1_STAGES],
        [s for s in plan if s[0] not in TABLE1_STAGES and s[0] != "record-static"],
    ]
    if args.lane is not None:
        lanes = [lanes[0] if args.lane == "table1" else lanes[1]]

    # the Table 2 stages, the closed-loop lane's last and longest, as two processes: by the
    # time they start the Table 1 lane is done or nearly
    table2_stages = table2_plans(plan)
    try:
        failures = run_lanes(
            stages,
            first,
            lanes,
            needs=lambda name: needs(name, plan),
            parts={name: split_cells(cells) for name, (cells, _) in table2_stages.items()},
            ready={name: settings for name, (_, settings) in table2_stages.items()},
        )
    except KeyboardInterrupt:
        print("[results] interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    if failures:
        print("\n".join(failures), file=sys.stderr)
        return 1
    if args.lane is not None and not all(stages.done(n, a, p_) for n, a, p_ in plan):
        print(f"[results] lane {args.lane} done; run without --lane to write the page")
        return 0
    if not doc.is_file():
        doc.parent.mkdir(parents=True, exist_ok=True)
        doc.write_text(DOC.read_text("utf-8"), "utf-8")
    doc.write_text(fill_page(doc.read_text("utf-8"), blocks(size, p, stages, started)), "utf-8")
    print(f"[results] wrote {doc}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
