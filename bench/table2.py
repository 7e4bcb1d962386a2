"""The Table 2 analog and the grasp-adjustment rates on the simulated rig.

**Table 2.** For each model variant (``RUN/<variant>/model.ckpt`` of one or more ``vt-train``
runs), closed-loop fills with ``vt-fill``'s code (:func:`replay.fill.run_fill_batch`) to each
target (40, 80, 120, 140 ml, the paper's), with and without the causal filter, at 5 and at
15 ml/s (the simulated pump's maximum, the paper's stated weakness). A model that reads no
image runs on a camera-free simulated rig (``SimRig(camera=False)``: the same physics and
tactile streams, no frames drawn), several times faster, so it gets more fills per cell
(``--runs-tactile``, default 50) than a model that reads the camera (``--runs``, default 20).
``--interval VARIANTS`` adds rows with the interval stop rule (the pump stops when the lower end
of the checkpoint's split-conformal interval reaches the target).

The paper's error is ``E = |Ve - Vg|``: ``Ve`` the expected volume (the target), ``Vg`` the volume
in the cup after the pump stopped (exact in the simulator), over every fill of the cell however
it ended. Separately, the estimate's error when it stopped the pump (``|estimate - ground truth|``
at the stopping frame, over the fills the controller stopped), and how every fill ended: stopped
by the controller, by the protocol's 150 ml safety limit, or by its time limit.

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

    .venv/bin/python bench/table2.py --run runs/cl/train-tactile --run runs/cl/train-fused \\
        --out runs/cl/table2
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import json
import math
import shutil
import statistics
import sys
import time
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from schemas.metadata import MAX_VOLUME_ML

TARGETS_ML = (40.0, 80.0, 120.0, 140.0)
FLOWS_ML_S = (5.0, 15.0)
VARIANTS = ("tactile-multi", "tactile-multi-raw", "fused-multi")
GRIP_THRESHOLD_ML = 50.0
"""Eq. 4.2's theta1: below it the grasp controller's light plan."""
STRESS_GRIP_N = 0.8
"""The reduced nominal grip of the grasp evaluation (a full cup needs ~0.7 N in the simulator)."""
Z95 = 1.959963984540054
ENDINGS = ("controller", "volume_limit", "time_limit")
WITH, WITHOUT = "grasp controller", "no grasp controller"

# Cost model of one fill, for the printed estimate and the ETA (the ETA is re-fitted to the
# wall times measured as cells finish). Simulated seconds around the fill phase, and simulated
# seconds per wall second of a closed-loop fill; measured on the 2-core machine with
# bench/results.py --size tiny (docs/results.md, "Wall time").
PRE_FILL_S = 2.2
"""Approach (baseline frames), close and lift before the pump starts."""
POST_FILL_S = 1.2
"""Release after the hold."""
CARRY_S = 4.5
"""The carry move's two legs and dwell (``CarryMove``)."""
SIM_PER_WALL_CAMERA = 1.8
"""A fused model at the ``cpu`` preset's 64 px on a rig that draws the camera."""
SIM_PER_WALL_CAMERA_FREE = 45.0
"""A tactile-only model on the camera-free rig."""


# -- the plan ------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Cell:
    """One batch of fills: a model, a target, a flow, filter on/off, a stop rule."""

    kind: str
    """``fill`` (Table 2) or ``grasp`` (the grasp evaluation: two arms of ``runs`` each)."""
    variant: str
    target_ml: float
    flow_ml_s: float
    filter: bool
    stop_rule: str
    runs: int
    camera: bool
    grip_force_n: float | None = None
    """Grasp cells: the nominal grip (None: the rig's)."""

    @property
    def name(self) -> str:
        if self.kind == "grasp":
            force = "default" if self.grip_force_n is None else f"{self.grip_force_n:g}N"
            return f"grasp-{self.variant}-{force}-{self.target_ml:g}"
        return (
            f"{self.variant}-{self.stop_rule}-flow{self.flow_ml_s:g}-filter{int(self.filter)}"
            f"-{self.target_ml:g}"
        )

    def fills(self) -> int:
        return self.runs * (2 if self.kind == "grasp" else 1)

    def simulated_s(self, hold_s: float) -> float:
        """Expected simulated seconds of the whole cell (a fill that never stops runs to the
        safety limit; the estimate assumes it stops at the target)."""
        one = PRE_FILL_S + min(self.target_ml, MAX_VOLUME_ML) / self.flow_ml_s + hold_s
        one += POST_FILL_S + (CARRY_S if self.kind == "grasp" else 0.0)
        return one * self.fills()

    def expected_wall_s(self, hold_s: float) -> float:
        rate = SIM_PER_WALL_CAMERA if self.camera else SIM_PER_WALL_CAMERA_FREE
        return self.simulated_s(hold_s) / rate


def reads_image(variant: str) -> bool:
    """Whether a variant name is that of a model with an image branch (vision-, fused-)."""
    return not variant.startswith("tactile-")


def plan_cells(
    variants: Sequence[str],
    *,
    camera: dict[str, bool] | None = None,
    runs: int = 20,
    runs_tactile: int = 50,
    targets: Sequence[float] = TARGETS_ML,
    flows: Sequence[float] = FLOWS_ML_S,
    interval: Sequence[str] = (),
    grasp_variant: str | None = "tactile-multi",
    grasp_runs: int = 50,
    grasp_targets: Sequence[float] = TARGETS_ML,
    grasp_forces: Sequence[float | None] = (None, STRESS_GRIP_N),
    grasp_flow_ml_s: float = 5.0,
) -> list[Cell]:
    """Every cell, in the order they run. ``camera``: whether each variant reads the camera
    (default: from its name); a variant that does not runs camera-free with ``runs_tactile``."""
    cam = {v: reads_image(v) for v in [*variants, grasp_variant or ""]}
    cam.update(camera or {})
    cells: list[Cell] = []
    for variant in variants:
        n = runs if cam[variant] else runs_tactile
        rules = ["estimate"] + (["interval"] if variant in interval else [])
        for rule in rules:
            for flow in flows:
                for filt in (False, True):
                    for target in targets:
                        cells.append(
                            Cell("fill", variant, target, flow, filt, rule, n, cam[variant])
                        )
    if grasp_variant:
        for force in grasp_forces:
            for target in grasp_targets:
                cells.append(
                    Cell(
                        "grasp",
                        grasp_variant,
                        target,
                        grasp_flow_ml_s,
                        False,
                        "estimate",
                        grasp_runs,
                        cam[grasp_variant],
                        force,
                    )
                )
    return cells


def estimate_wall_s(cells: Iterable[Cell], hold_s: float) -> float:
    return sum(c.expected_wall_s(hold_s) for c in cells)


# -- statistics ----------------------------------------------------------------------------------


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a proportion ``k / n`` (``(nan, nan)`` for ``n == 0``)."""
    if n <= 0:
        return math.nan, math.nan
    p = k / n
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z / (1 + z2 / n) * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def newcombe(k1: int, n1: int, k2: int, n2: int, z: float = Z95) -> tuple[float, float]:
    """Newcombe's hybrid-score interval (his method 10) for ``k1/n1 - k2/n2``, from the two
    Wilson intervals. For independent samples; on paired runs (the same worlds in both arms)
    with positively correlated outcomes it is conservative."""
    if n1 <= 0 or n2 <= 0:
        return math.nan, math.nan
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson(k1, n1, z)
    l2, u2 = wilson(k2, n2, z)
    d = p1 - p2
    return (
        d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2),
        d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2),
    )


def _stats(values: list[float]) -> dict[str, Any]:
    if not values:
        return {"mean": None, "sd": None, "n": 0}
    sd = statistics.stdev(values) if len(values) > 1 else None
    return {"mean": statistics.fmean(values), "sd": sd, "n": len(values)}


def fill_stats(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """From the runs of one cell (``run_fill_batch``'s ``runs_detail`` entries): the paper's
    E = |Ve - Vg| with Ve the target (every run whose final volume is known), Vg - Ve, the
    estimate's error at the stop (runs with a stop and a ground truth then), how each fill
    ended, and the share of stops whose interval held the ground truth."""
    finals = [r for r in runs if r.get("final_ml") is not None]
    errors = [abs(float(r["final_ml"]) - float(r["target_ml"])) for r in finals]
    signed = [float(r["final_ml"]) - float(r["target_ml"]) for r in finals]
    at_stop = [
        abs(float(r["stop_estimate_ml"]) - float(r["stop_ground_truth_ml"]))
        for r in runs
        if r.get("stop_estimate_ml") is not None and r.get("stop_ground_truth_ml") is not None
    ]
    ended = Counter(r.get("fill_stop") or f"not complete ({r.get('status')})" for r in runs)
    inside = [
        bool(r["truth_in_interval_at_stop"])
        for r in runs
        if r.get("truth_in_interval_at_stop") is not None
    ]
    return {
        "fills": len(runs),
        "error_ml": _stats(errors),
        "final_minus_target_ml": _stats(signed),
        "estimate_error_at_stop_ml": _stats(at_stop),
        "ended_by": dict(sorted(ended.items())),
        "truth_in_interval_at_stop": {"inside": sum(inside), "n": len(inside)},
    }


def grasp_stats(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Success (complete, no slip, no excessive deformation) and the mean commanded grip below
    50 ml (each run's ``grip_below_n``, None when it never held less than 50 ml)."""
    ok = [
        r.get("status") == "complete" and r["slips"] == 0 and r["deformations"] == 0 for r in runs
    ]
    grips = [float(r["grip_below_n"]) for r in runs if r.get("grip_below_n") is not None]
    return {
        "runs": len(runs),
        "success": sum(ok),
        "runs_with_slip": sum(r["slips"] > 0 for r in runs),
        "runs_with_deformation": sum(r["deformations"] > 0 for r in runs),
        "grip_below_n": _stats(grips),
    }


# -- rendering -----------------------------------------------------------------------------------


def _num(v: float | None, digits: int = 1, sign: bool = False) -> str:
    if v is None or not math.isfinite(v):
        return "-"
    return f"{v:+.{digits}f}" if sign else f"{v:.{digits}f}"


def _mean_sd(s: dict[str, Any]) -> str:
    if s["mean"] is None:
        return "-"
    text = _num(s["mean"])
    return text + (f" ± {_num(s['sd'])}" if s["sd"] is not None else " (n=1)")


def _ended(ended: dict[str, int]) -> str:
    parts = [str(ended.get(k, 0)) for k in ENDINGS]
    other = {k: n for k, n in ended.items() if k not in ENDINGS}
    text = " / ".join(parts)
    if other:
        text += " (" + ", ".join(f"{n} {k}" for k, n in other.items()) + ")"
    return text


def _cell_runs(cell: dict[str, Any], *, grasp: bool | None = None) -> list[dict[str, Any]]:
    runs = cell["summary"]["runs_detail"]
    if grasp is None:
        return list(runs)
    return [r for r in runs if bool(r.get("grasp_controller")) == grasp]


def fill_table(cells: Sequence[dict[str, Any]]) -> list[str]:
    """The Table 2 analog: one row per cell."""
    lines = [
        "| model | stop rule | filter | flow (ml/s) | target Ve (ml) | fills | "
        "**E = abs(Ve - Vg)** (ml) | Vg - Ve (ml) | estimate error at the stop (ml) | "
        "ended by controller / safety limit / time limit |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for c in cells:
        s = fill_stats(_cell_runs(c))
        est = s["estimate_error_at_stop_ml"]
        est_text = _mean_sd(est) + (f" (n={est['n']})" if est["n"] != s["fills"] else "")
        lines.append(
            f"| {c['variant']} | {c['stop_rule']} | {'on' if c['filter'] else 'off'} | "
            f"{c['flow_ml_s']:g} | {c['target_ml']:g} | {s['fills']} | "
            f"**{_mean_sd(s['error_ml'])}** | {_num(s['final_minus_target_ml']['mean'], sign=True)}"
            f" | {est_text} | {_ended(s['ended_by'])} |"
        )
    return lines


def endings_lines(cells: Sequence[dict[str, Any]]) -> list[str]:
    """Per model and stop rule: how many of its fills ended at the safety and time limits."""
    totals: dict[tuple[str, str], Counter[str]] = {}
    for c in cells:
        s = fill_stats(_cell_runs(c))
        key = (c["variant"], c["stop_rule"])
        totals.setdefault(key, Counter()).update(s["ended_by"])
        totals[key]["fills"] += s["fills"]
    lines = []
    for (variant, rule), t in totals.items():
        n = t["fills"]
        lim, tim = t.get("volume_limit", 0), t.get("time_limit", 0)
        lines.append(
            f"- {variant}, stop rule {rule}: {lim} of {n} fills "
            f"({100 * lim / n if n else math.nan:.1f} %) ended at the {MAX_VOLUME_ML:g} ml "
            "safety limit, "
            f"{tim} ({100 * tim / n if n else math.nan:.1f} %) at the time limit."
        )
    return lines


def _rate(k: int, n: int) -> str:
    if n == 0:
        return "-"
    lo, hi = wilson(k, n)
    return f"{100 * k / n:.0f} % ({k}/{n}; {100 * lo:.0f}-{100 * hi:.0f} %)"


def _diff(a: dict[str, Any], b: dict[str, Any]) -> str:
    if not a["runs"] or not b["runs"]:
        return "-"
    d = 100 * (a["success"] / a["runs"] - b["success"] / b["runs"])
    lo, hi = newcombe(a["success"], a["runs"], b["success"], b["runs"])
    return f"{d:+.0f} pt ({100 * lo:+.0f} to {100 * hi:+.0f})"


def _grip(a: dict[str, Any], b: dict[str, Any]) -> str:
    ga, gb = a["grip_below_n"], b["grip_below_n"]
    if ga["mean"] is None or gb["mean"] is None:
        return "-"
    saved = gb["mean"] - ga["mean"]
    return f"{ga['mean']:.2f} / {gb['mean']:.2f} (saved {saved:.2f})"


def _grasp_row(label: str, target: str, runs: list[dict[str, Any]]) -> str:
    a = grasp_stats([r for r in runs if r.get("grasp_controller")])
    b = grasp_stats([r for r in runs if not r.get("grasp_controller")])
    return (
        f"| {label} | {target} | {_rate(a['success'], a['runs'])} | "
        f"{_rate(b['success'], b['runs'])} | {_diff(a, b)} | "
        f"{a['runs_with_slip']} / {b['runs_with_slip']} | "
        f"{a['runs_with_deformation']} / {b['runs_with_deformation']} | {_grip(a, b)} |"
    )


def grasp_table(cells: Sequence[dict[str, Any]]) -> list[str]:
    """Success rates with and without the grasp controller, per grip and target, and pooled
    over the targets of each grip."""
    lines = [
        "| nominal grip (N) | target (ml) | success with the controller (95 % CI) | without "
        "(95 % CI) | difference (95 % CI) | runs with a slip, with / without | "
        "runs with excessive deformation, with / without | mean commanded grip below 50 ml, "
        "with / without (N) |",
        "|---|---:|---|---|---|---|---|---|",
    ]
    by_force: dict[str, list[dict[str, Any]]] = {}
    for c in cells:
        force = "rig default" if c["grip_force_n"] is None else f"{c['grip_force_n']:g}"
        runs = _cell_runs(c)
        by_force.setdefault(force, []).extend(runs)
        lines.append(_grasp_row(force, f"{c['target_ml']:g}", runs))
    if len(cells) > len(by_force):
        for force, runs in by_force.items():
            lines.append(_grasp_row(f"**{force}**", "**all**", runs))
    return lines


def render_fills(record: dict[str, Any]) -> list[str]:
    """The Table 2 analog of a table2.json record, with its caption (empty: no fill cells)."""
    s = record["settings"]
    fills = [c for c in record["cells"] if c["kind"] == "fill"]
    if not fills:
        return []
    counts = sorted({(c["variant"], c["runs"], c["camera"]) for c in fills})
    sizes = "; ".join(
        f"{v}: {n} per cell" + ("" if cam else ", camera-free rig") for v, n, cam in counts
    )
    return [
        "Closed-loop fills on the simulated rig (" + sizes + f"; hold {s['hold_s']:g} s, "
        f"world seed {s['seed']}). **E = abs(Ve - Vg)**: Ve the target, Vg the volume in the "
        "cup after the pump stopped (exact in the simulator), mean ± sd over every fill of "
        "the cell, however it ended. Estimate error at the stop: abs(estimate - ground "
        "truth) at the frame that stopped the pump, over the fills the controller stopped "
        "(n= when fewer). Stop rule `estimate`: the paper's (the estimate reaches Ve); "
        "`interval`: the lower end of the checkpoint's interval reaches Ve.",
        "",
        *fill_table(fills),
        "",
        *endings_lines(fills),
    ]


def render_grasp(record: dict[str, Any]) -> list[str]:
    """The grasp-adjustment table of a table2.json record (empty: no grasp cells)."""
    s = record["settings"]
    grasp = [c for c in record["cells"] if c["kind"] == "grasp"]
    if not grasp:
        return []
    g = grasp[0]
    return [
        f"Grasp adjustment ({g['variant']}, {g['runs']} carries per arm and cell"
        + ("" if g["camera"] else ", camera-free rig")
        + f", {g['flow_ml_s']:g} ml/s, filter off, world seed {s['seed'] + 1}): each world "
        "filled and "
        "carried (0.25 m sideways, 0.10 m up, and back) twice, with and without the grasp "
        "controller. Success = no slip and no excessive deformation from the fill's start "
        "to the release; 95 % Wilson intervals; the difference (with - without) in "
        "percentage points with Newcombe's hybrid-score interval (for independent arms; "
        "conservative for these paired ones). Grip: the commanded force averaged over the "
        "ground-truth samples below 50 ml between the fill's start and the release, mean "
        "over the runs.",
        "",
        *grasp_table(grasp),
    ]


def render(record: dict[str, Any]) -> str:
    """table2.md from a table2.json record."""
    fills, grasp = render_fills(record), render_grasp(record)
    return "\n".join(fills + ([""] if fills and grasp else []) + grasp) + "\n"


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


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, allow_nan=False, default=_jsonable), "utf-8")
    tmp.replace(path)


def _jsonable(v: Any) -> Any:
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"not JSON: {v!r}")


def _clean(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    return obj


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
        type=Path,
        action="append",
        required=True,
        help="vt-train output folder holding VARIANT/model.ckpt (repeat for several runs)",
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
        "hold_s": args.hold_s,
        "seed": args.seed,
        "grasp_variant": args.grasp_variant,
        "grasp_runs": args.grasp_runs,
        "grasp_targets_ml": list(args.grasp_targets),
        "grasp_forces_n": list(args.grasp_forces),
    }


def _find_models(runs: Sequence[Path], variants: Iterable[str]) -> dict[str, Path]:
    from schemas.errors import VtError

    models: dict[str, Path] = {}
    for v in dict.fromkeys(variants):
        found = [r / v / "model.ckpt" for r in runs if (r / v / "model.ckpt").is_file()]
        if not found:
            where = ", ".join(str(r) for r in runs)
            raise VtError(
                f"no {v}/model.ckpt in {where} (vt-train output folders, with final models)"
            )
        if len(found) > 1:
            raise VtError(f"{v}: a checkpoint in several runs ({', '.join(map(str, found))})")
        models[v] = found[0]
    return models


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
    unknown = [v for v in args.interval if v not in args.variants]
    if unknown:
        raise ConfigError(f"--interval {','.join(unknown)}: not among --variants")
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
    camera = {v: e.uses_image for v, e in estimators.items()}
    plan = plan_cells(
        args.variants,
        camera=camera,
        runs=args.runs,
        runs_tactile=args.runs_tactile,
        targets=args.targets,
        flows=args.flows,
        interval=args.interval,
        grasp_variant=grasp_variant,
        grasp_runs=args.grasp_runs,
        grasp_targets=args.grasp_targets,
        grasp_forces=args.grasp_forces,
        grasp_flow_ml_s=args.flows[0],
    )
    expected = estimate_wall_s(plan, args.hold_s)
    print(
        f"[table2] {len(plan)} cells, {sum(c.fills() for c in plan)} fills; estimated "
        f"{_fmt_s(expected)} on 2 cores",
        flush=True,
    )
    if args.estimate:
        return 0
    cells_dir.mkdir(parents=True, exist_ok=True)
    _write_json(args.out / "settings.json", settings)
    rigs: dict[bool, Any] = {}
    done: list[dict[str, Any]] = []
    t0 = time.monotonic()
    spent: dict[bool, float] = {}
    spent_expected: dict[bool, float] = {}
    with contextlib.ExitStack() as stack:
        for i, cell in enumerate(plan):
            path = cells_dir / f"{cell.name}.json"
            if path.is_file():
                done.append(json.loads(path.read_text("utf-8")))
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
                grasp_eval=cell.kind == "grasp",
                grip_force_n=cell.grip_force_n,
                stop_rule=cell.stop_rule,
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
            _write_json(path, _clean(record))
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
            )
            s = fill_stats(_cell_runs(record, grasp=True if cell.kind == "grasp" else None))
            print(
                f"[table2 {time.monotonic() - t0:.0f} s, {i + 1}/{len(plan)}, about "
                f"{_fmt_s(eta)} left] {cell.name}: E {_mean_sd(s['error_ml'])} ml, ended "
                f"{_ended(s['ended_by'])} ({seconds:.0f} s)",
                flush=True,
            )
    record = {
        "settings": settings,
        "seconds_fills": sum(c["seconds"] for c in done),
        "cells": done,
    }
    text = render(record)
    _write_json(args.out / "table2.json", record)
    (args.out / "table2.md").write_text(text, encoding="utf-8")
    print(text)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    from schemas.errors import VtError

    args = _parser().parse_args(argv)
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
