"""The Table 2 analog and the grasp-adjustment rates on the simulated rig.

**Table 2.** For each model variant (``RUN/<variant>/model.ckpt`` of one or more ``vt-train``
runs), closed-loop fills with ``vt-fill``'s code (:func:`replay.fill.run_fill_batch`) to each
target (40, 80, 120, 140 ml, the paper's), with and without the causal filter, at 5 and at
15 ml/s (the simulated pump's maximum, the paper's stated weakness). A model that reads no
image runs on a camera-free simulated rig (``SimRig(camera=False)``: the same physics and
tactile streams, no frames drawn), several times faster, so it gets more fills per cell
(``--runs-tactile``, default 50) than a model that reads the camera (``--runs``, default 20).
``--interval VARIANTS`` adds rows with the interval stop rule (the pump stops when the lower end
of the checkpoint's split-conformal interval reaches the target), ``--lead VARIANTS`` rows with
the lead rule (eq. 4.1 with the simulated pump chain's dead time as the pump law's lead).
``--cells PATTERNS`` runs only the cells whose names match (shell patterns, comma-separated), so
that two processes (one per core) can share one ``--out`` with disjoint patterns; the table is
written from the cells that have their file (``missing`` in table2.json lists the others, and
the table says how many); ``--resume`` with a pattern that matches nothing renders again.

The paper's error is ``E = |Ve - Vg|``: ``Ve`` the expected volume (the target), ``Vg`` the volume
in the cup after the pump stopped (exact in the simulator), over every fill of the cell however
it ended. Separately, the estimate's error when it stopped the pump (``|estimate - ground truth|``
at the stopping frame, over the fills the controller stopped), and how every fill ended: stopped
by the controller, by the protocol's safety limit (168 ml commanded: the labelled range
and the pump's calibration margin), or by its time limit.

**Grasp adjustment.** Fills followed by a carry move (``replay.fill.CarryMove``), each world run
twice, with and without the grasp controller, ``--grasp-runs`` carries per arm and cell (default
50, with a tactile-only model on the camera-free rig), at the rig's nominal grip force and at a
reduced one at which a full cup is near the friction limit. Success = neither slip nor excessive
deformation from the fill's start to the release, as a rate with its 95 % Wilson interval, and
the difference of the rates with Newcombe's hybrid-score interval; and the grip force the
controller saves while the cup holds less than 50 ml (the mean commanded force over the
ground-truth samples below 50 ml, fill start to release, with against without).

Run ``i`` of every cell uses the same world seed, so the variants see the same perturbations.
Writes ``OUT/table2.md`` (also printed), ``OUT/table2.json`` (settings, every cell's summary and
run, wall times) and ``OUT/cells/*.json`` (one per finished cell: ``--resume`` skips them). Only
the first fill log of each cell is kept unless ``--keep-logs``.

Run (hours at the default sizes on 2 cores; ``--runs 2 --runs-tactile 2 --grasp-runs 2`` for a
first look)::

    .venv/bin/python bench/table2.py --run tactile-multi=runs/cl/train-tactile \\
        --run fused-multi=runs/cl/train-fused --out runs/cl/table2

(``VARIANT=RUN``: a ``--modality fused`` run also holds the vision-only and tactile-only models
the fused one is made of, so a variant in two runs is taken from the one named for it.)
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import fnmatch
import json
import shutil
import statistics
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from schemas.metadata import MAX_VOLUME_ML

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # bench/table2_tables.py, training.jsonfile

from bench.table2_plan import (  # noqa: E402
    CONFIRM_STEPS,
    FLOWS_ML_S,
    GRIP_THRESHOLD_ML,
    STRESS_GRIP_N,
    TARGETS_ML,
    VARIANTS,
    Cell,
    estimate_wall_s,
    plan_cells,
    sim_stop_lead_s,
    stop_law,
)
from bench.table2_tables import cell_runs, ended_text, fill_stats, mean_sd, render  # noqa: E402
from training.jsonfile import write_json  # noqa: E402

# -- measuring -----------------------------------------------------------------------------------


def grip_below(path: Path, threshold_ml: float = GRIP_THRESHOLD_ML) -> float | None:
    """Mean commanded grip force (N) over a fill log's ground-truth samples below
    ``threshold_ml`` from the fill's start to the release (the newest gripper command at each
    sample, whoever sent it); None when no sample qualifies."""
    from schemas import topics as T
    from schemas.log import open_log
    from schemas.messages import TrialEvent

    log = open_log(path, allow_truncated=True)
    start = end = None
    times: list[int] = []
    forces: list[float] = []
    samples: list[tuple[int, float]] = []
    for m in log.messages([T.EVENTS, T.GRIPPER_COMMAND, T.GROUND_TRUTH]):
        if m.topic == T.EVENTS:
            if m.message.kind == TrialEvent.PHASE:
                if m.message.phase == "fill" and start is None:
                    start = m.log_time_ns
                elif m.message.phase == "release" and end is None:
                    end = m.log_time_ns
        elif m.topic == T.GRIPPER_COMMAND:
            times.append(m.log_time_ns)
            forces.append(float(m.message.force_n))
        else:
            samples.append((m.log_time_ns, float(m.message.volume_ml)))
    if start is None:
        return None
    values = []
    for t, v in samples:
        if t < start or (end is not None and t >= end) or not v < threshold_ml:
            continue
        i = bisect.bisect_right(times, t)
        if i:
            values.append(forces[i - 1])
    return statistics.fmean(values) if values else None


def _prune(folder: Path, keep: bool) -> None:
    if keep:
        return
    for path in folder.glob("fill_*.mcap"):
        if not path.name.startswith("fill_0000"):
            path.unlink()


def _csv_floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(",") if v.strip())


def _csv(text: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in text.split(",") if v.strip())


def _forces(text: str) -> tuple[float | None, ...]:
    return tuple(None if v == "default" else float(v) for v in _csv(text))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--run",
        action="append",
        required=True,
        metavar="[VARIANT=]RUN",
        help="vt-train output folder holding VARIANT/model.ckpt (repeat for several runs); "
        "VARIANT=RUN takes that variant from that run alone",
    )
    p.add_argument("--out", type=Path, required=True, help="results folder (must not exist)")
    p.add_argument("--resume", action="store_true", help="continue OUT, skipping finished cells")
    p.add_argument(
        "--variants",
        type=_csv,
        default=VARIANTS,
        metavar="A,B",
        help=f"model variants (default {','.join(VARIANTS)})",
    )
    p.add_argument(
        "--targets",
        type=_csv_floats,
        default=TARGETS_ML,
        metavar="ML,..",
        help="default 40,80,120,140",
    )
    p.add_argument(
        "--flows", type=_csv_floats, default=FLOWS_ML_S, metavar="ML_S,..", help="default 5,15"
    )
    p.add_argument(
        "--runs", type=int, default=20, metavar="N", help="fills per cell, camera models (20)"
    )
    p.add_argument(
        "--runs-tactile",
        type=int,
        default=50,
        metavar="N",
        help="fills per cell, tactile-only models on the camera-free rig (50)",
    )
    p.add_argument(
        "--interval",
        type=_csv,
        default=(),
        metavar="A,B",
        help="variants that also get rows with the interval stop rule (default none)",
    )
    p.add_argument(
        "--lead",
        type=_csv,
        default=(),
        metavar="A,B",
        help="variants that also get rows with the lead stop rule (eq. 4.1 with the simulated "
        "pump chain's dead time as the pump law's lead; default none)",
    )
    p.add_argument(
        "--confirm",
        type=_csv,
        default=(),
        metavar="A,B",
        help="variants that also get rows with the confirm stop rule (eq. 4.1 on 2 consecutive "
        "tactile steps), and with it and the lead for variants in --lead too (default none)",
    )
    p.add_argument(
        "--cells",
        type=_csv,
        default=(),
        metavar="PAT,..",
        help="run only the cells whose names match one of these shell patterns (default all)",
    )
    p.add_argument("--hold-s", type=float, default=1.0, metavar="S", help="hold after a fill (1)")
    p.add_argument("--seed", type=int, default=0, help="world seed of the fills (0; grasp: +1)")
    p.add_argument(
        "--threads", type=int, default=1, metavar="N", help="torch threads (1: robust when shared)"
    )
    p.add_argument(
        "--grasp-variant",
        default="tactile-multi",
        metavar="NAME",
        help="model of the grasp evaluation (tactile-multi; '' skips it)",
    )
    p.add_argument(
        "--grasp-runs", type=int, default=50, metavar="N", help="carries per arm and cell (50)"
    )
    p.add_argument(
        "--grasp-targets",
        type=_csv_floats,
        default=TARGETS_ML,
        metavar="ML,..",
        help="default 40,80,120,140",
    )
    p.add_argument(
        "--grasp-forces",
        type=_forces,
        default=(None, STRESS_GRIP_N),
        metavar="N,..",
        help=f"nominal grips ('default': the rig's; default: default,{STRESS_GRIP_N:g})",
    )
    p.add_argument(
        "--no-grasp-controller",
        action="store_true",
        help="fill cells run the pump controller alone: no grip changes during the fill "
        "(the grasp evaluation compares both arms whatever this says)",
    )
    p.add_argument("--keep-logs", action="store_true", help="keep every fill log")
    p.add_argument(
        "--estimate", action="store_true", help="print the plan and its estimated time, and exit"
    )
    return p


def _settings(args: argparse.Namespace, models: dict[str, Path]) -> dict[str, Any]:
    return {
        "models": {v: str(p) for v, p in models.items()},
        "variants": list(args.variants),
        "targets_ml": list(args.targets),
        "flows_ml_s": list(args.flows),
        "runs": args.runs,
        "runs_tactile": args.runs_tactile,
        "interval": list(args.interval),
        **({"lead": list(args.lead), "stop_lead_s": sim_stop_lead_s()} if args.lead else {}),
        **({"confirm": list(args.confirm), "stop_confirm": CONFIRM_STEPS} if args.confirm else {}),
        "hold_s": args.hold_s,
        "seed": args.seed,
        "grasp_variant": args.grasp_variant,
        "grasp_runs": args.grasp_runs,
        "grasp_targets_ml": list(args.grasp_targets),
        "grasp_forces_n": list(args.grasp_forces),
        **({"grasp_controller": False} if args.no_grasp_controller else {}),
    }


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    return _parser().parse_args(argv)


def plan_of(args: argparse.Namespace, camera: dict[str, bool] | None = None) -> list[Cell]:
    """The cells a command line asks for, in the order they run (``camera``: whether each
    variant reads the camera, from its checkpoint; default: from its name)."""
    return plan_cells(
        args.variants,
        camera=camera,
        runs=args.runs,
        runs_tactile=args.runs_tactile,
        targets=args.targets,
        flows=args.flows,
        interval=args.interval,
        lead=args.lead,
        confirm=args.confirm,
        grasp_variant=args.grasp_variant or None,
        grasp_runs=args.grasp_runs,
        grasp_targets=args.grasp_targets,
        grasp_forces=args.grasp_forces,
        grasp_flow_ml_s=args.flows[0],
    )


def _find_models(runs: Sequence[str], variants: Iterable[str]) -> dict[str, Path]:
    """Each variant's checkpoint: ``VARIANT/model.ckpt`` in the one ``--run`` folder that has it,
    or in the folder named for it (``--run VARIANT=RUN``: a ``--modality fused`` run also holds
    the vision and tactile models it is made of)."""
    from schemas.errors import VtError

    named: dict[str, Path] = {}
    folders: list[Path] = []
    for arg in runs:
        variant, eq, folder = arg.partition("=")
        if eq and variant and "/" not in variant and not Path(arg).exists():
            named[variant] = Path(folder)
        else:
            folders.append(Path(arg))
    models: dict[str, Path] = {}
    for v in dict.fromkeys(variants):
        where = [named[v]] if v in named else folders
        found = [r / v / "model.ckpt" for r in where if (r / v / "model.ckpt").is_file()]
        if not found:
            raise VtError(
                f"no {v}/model.ckpt in {', '.join(map(str, where)) or 'no --run folder'} "
                "(vt-train output folders, with final models)"
            )
        if len(found) > 1:
            raise VtError(f"{v}: a checkpoint in several runs ({', '.join(map(str, found))})")
        models[v] = found[0]
    return models


def _chosen(name: str, patterns: Sequence[str]) -> bool:
    return not patterns or any(fnmatch.fnmatchcase(name, p) for p in patterns)


def _fmt_s(s: float) -> str:
    s = max(0.0, s)
    return f"{s / 3600:.1f} h" if s >= 5400 else f"{s / 60:.0f} min" if s >= 90 else f"{s:.0f} s"


def run(args: argparse.Namespace) -> int:
    from replay.estimator import Estimator
    from replay.fill import run_fill_batch
    from replay.filters import FilterConfig
    from rigs.sim import SimRig
    from schemas.errors import ConfigError, OutputExistsError

    grasp_variant = args.grasp_variant or None
    for flag, n in (("--runs", args.runs), ("--runs-tactile", args.runs_tactile)):
        if n < 1:
            raise ConfigError(f"{flag} {n}: need at least 1")
    if grasp_variant and args.grasp_runs < 1:
        raise ConfigError(f"--grasp-runs {args.grasp_runs}: need at least 1")
    if not args.targets or not all(0 < t <= MAX_VOLUME_ML for t in args.targets):
        raise ConfigError(f"--targets: each in (0, {MAX_VOLUME_ML:g}] ml")
    if not args.flows or not all(f > 0 for f in args.flows):
        raise ConfigError("--flows: each above 0 ml/s")
    for flag, chosen in (
        ("--interval", args.interval),
        ("--lead", args.lead),
        ("--confirm", args.confirm),
    ):
        unknown = [v for v in chosen if v not in args.variants]
        if unknown:
            raise ConfigError(f"{flag} {','.join(unknown)}: not among --variants")
    models = _find_models(args.run, [*args.variants, *([grasp_variant] if grasp_variant else [])])
    if args.out.exists() and not args.estimate and not args.resume:
        raise OutputExistsError(args.out, "pass another --out, or --resume")
    estimators = {v: Estimator.load(p, threads=args.threads) for v, p in models.items()}
    settings = _settings(args, models)
    settings["model_ids"] = {v: e.model_id for v, e in estimators.items()}
    cells_dir = args.out / "cells"
    if args.out.exists() and not args.estimate:
        old = json.loads((args.out / "settings.json").read_text("utf-8"))
        if old != json.loads(json.dumps(settings)):
            raise ConfigError(
                f"{args.out} holds a run with other settings or models; pass another --out"
            )
    for v in args.interval:
        if estimators[v].interval_ml is None:
            raise ConfigError(f"--interval {v}: its checkpoint carries no interval")
    plan = plan_of(args, camera={v: e.uses_image for v, e in estimators.items()})
    expected = estimate_wall_s(plan, args.hold_s)
    print(
        f"[table2] {len(plan)} cells, {sum(c.fills() for c in plan)} fills; estimated "
        f"{_fmt_s(expected)} on 2 cores",
        flush=True,
    )
    if args.estimate:
        return 0
    cells_dir.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "settings.json", settings)
    rigs: dict[bool, Any] = {}
    done: list[dict[str, Any]] = []
    t0 = time.monotonic()
    spent: dict[bool, float] = {}
    spent_expected: dict[bool, float] = {}
    chosen = [c for c in plan if _chosen(c.name, args.cells)]
    with contextlib.ExitStack() as stack:
        for i, cell in enumerate(plan):
            path = cells_dir / f"{cell.name}.json"
            if path.is_file():
                done.append(json.loads(path.read_text("utf-8")))
                continue
            if cell not in chosen:
                continue
            folder = args.out / "logs" / cell.name
            if folder.exists():  # a cell cut short: its fills are redone from its first run
                shutil.rmtree(folder)
            if cell.camera not in rigs:
                rigs[cell.camera] = stack.enter_context(SimRig(camera=cell.camera))
            start = time.monotonic()
            summary = run_fill_batch(
                rig=rigs[cell.camera],
                estimator=estimators[cell.variant],
                out=folder,
                target_ml=cell.target_ml,
                runs=cell.runs,
                seed=args.seed + (1 if cell.kind == "grasp" else 0),
                flow_ml_s=cell.flow_ml_s,
                hold_s=args.hold_s,
                filter_config=FilterConfig() if cell.filter else None,
                grasp=cell.kind == "grasp" or not args.no_grasp_controller,
                grasp_eval=cell.kind == "grasp",
                grip_force_n=cell.grip_force_n,
                **stop_law(cell.stop_rule),  # type: ignore[arg-type]
            )
            if summary.get("stopped"):
                # as vt-record: a fill that did not complete ends the batch; its log is kept
                print(f"[table2] {cell.name}: {summary['stopped']}", file=sys.stderr)
                return 130 if summary["stopped"]["status"] == "interrupted" else 1
            if cell.kind == "grasp":
                for r in summary["runs_detail"]:
                    r["grip_below_n"] = grip_below(Path(r["log"]))
            seconds = time.monotonic() - start
            _prune(folder, args.keep_logs)
            record = {**asdict(cell), "name": cell.name, "seconds": seconds, "summary": summary}
            write_json(path, record)
            done.append(record)
            # the ETA: the cost model, scaled by what this machine measured so far (camera and
            # camera-free fills separately)
            spent[cell.camera] = spent.get(cell.camera, 0.0) + seconds
            spent_expected[cell.camera] = spent_expected.get(cell.camera, 0.0) + (
                cell.expected_wall_s(args.hold_s)
            )
            eta = sum(
                c.expected_wall_s(args.hold_s)
                * (spent[c.camera] / spent_expected[c.camera] if c.camera in spent else 1.0)
                for c in plan[i + 1 :]
                if c in chosen
            )
            s = fill_stats(cell_runs(record, grasp=True if cell.kind == "grasp" else None))
            print(
                f"[table2 {time.monotonic() - t0:.0f} s, {i + 1}/{len(plan)}, about "
                f"{_fmt_s(eta)} left] {cell.name}: E {mean_sd(s['error_ml'])} ml, ended "
                f"{ended_text(s['ended_by'], s['limit_below_target'])} ({seconds:.0f} s)",
                flush=True,
            )
    ran = {c["name"] for c in done}
    missing = [c.name for c in plan if c.name not in ran]
    if missing:
        print(f"[table2] {len(missing)} of {len(plan)} cells not run yet", flush=True)
    record = {
        "settings": settings,
        "missing": missing,
        "seconds_fills": sum(c["seconds"] for c in done),
        "cells": done,
    }
    text = render(record)
    write_json(args.out / "table2.json", record)
    (args.out / "table2.md").write_text(text, encoding="utf-8")
    print(text)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    from schemas.errors import VtError

    args = parse_args(argv)
    try:
        return run(args)
    except VtError as exc:
        print(f"table2: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("table2: interrupted; --resume continues with the unfinished cells", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
