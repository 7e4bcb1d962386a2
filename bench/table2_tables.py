"""The statistics and the tables of ``bench/table2.py``: the paper's E per cell, the grasp
success rates with their Wilson and Newcombe intervals, and the Markdown of Table 2 and the
grasp-adjustment table (``table2.md`` and the blocks of docs/results.md)."""

from __future__ import annotations

import math
import statistics
from collections import Counter
from collections.abc import Sequence
from typing import Any

from recorder.protocol import fill_safety_limit_ml
from rigs.sim import SimConfig
from schemas.metadata import MAX_VOLUME_ML

Z95 = 1.959963984540054
ENDINGS = ("controller", "volume_limit", "time_limit")
_LIMIT_ML = fill_safety_limit_ml(MAX_VOLUME_ML, SimConfig().pump.calibration_tolerance_frac)
"""The protocol's fill safety limit on the simulated rig the cells run on (commanded ml)."""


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
    # a fill the limit ended with the cup still below Ve: the pump delivered less than it was
    # commanded, so the cup never held the target, and no estimate should have stopped it
    short = sum(
        r.get("fill_stop") == "volume_limit"
        and r.get("final_ml") is not None
        and float(r["final_ml"]) < float(r["target_ml"])
        for r in runs
    )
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
        "limit_below_target": short,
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


def mean_sd(s: dict[str, Any]) -> str:
    if s["mean"] is None:
        return "-"
    text = _num(s["mean"])
    return text + (f" ± {_num(s['sd'])}" if s["sd"] is not None else " (n=1)")


def ended_text(ended: dict[str, int], below_target: int = 0) -> str:
    parts = [str(ended.get(k, 0)) for k in ENDINGS]
    if below_target:
        parts[1] += f" ({below_target} below Ve)"
    other = {k: n for k, n in ended.items() if k not in ENDINGS}
    text = " / ".join(parts)
    if other:
        text += " (" + ", ".join(f"{n} {k}" for k, n in other.items()) + ")"
    return text


def cell_runs(cell: dict[str, Any], *, grasp: bool | None = None) -> list[dict[str, Any]]:
    runs = cell["summary"]["runs_detail"]
    if grasp is None:
        return list(runs)
    return [r for r in runs if bool(r.get("grasp_controller")) == grasp]


def fill_table(cells: Sequence[dict[str, Any]], *, grasp_controller: bool = True) -> list[str]:
    """The Table 2 analog: one row per cell (``grasp_controller`` False: fills without grip
    changes, which the E column's header says)."""
    alone = "" if grasp_controller else ", pump controller alone"
    lines = [
        "| model | stop rule | filter | flow (ml/s) | target Ve (ml) | fills | "
        f"**E = abs(Ve - Vg)**{alone} (ml) | Vg - Ve (ml) | estimate error at the stop (ml) | "
        "ended by controller / safety limit / time limit |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for c in cells:
        s = fill_stats(cell_runs(c))
        est = s["estimate_error_at_stop_ml"]
        est_text = mean_sd(est) + (f" (n={est['n']})" if est["n"] != s["fills"] else "")
        lines.append(
            f"| {c['variant']} | {c['stop_rule']} | {'on' if c['filter'] else 'off'} | "
            f"{c['flow_ml_s']:g} | {c['target_ml']:g} | {s['fills']} | "
            f"**{mean_sd(s['error_ml'])}** | {_num(s['final_minus_target_ml']['mean'], sign=True)}"
            f" | {est_text} | {ended_text(s['ended_by'], s['limit_below_target'])} |"
        )
    return lines


def _read_low(rule: str) -> str:
    """Why a fill with the cup at or past Ve ran to the safety limit, under each stop rule."""
    if rule == "interval":
        return "the interval's lower end still below Ve"
    return "an estimate that read low"


def endings_lines(cells: Sequence[dict[str, Any]]) -> list[str]:
    """Per model and stop rule: how many of its fills ended at the safety and time limits."""
    totals: dict[tuple[str, str], Counter[str]] = {}
    for c in cells:
        s = fill_stats(cell_runs(c))
        key = (c["variant"], c["stop_rule"])
        totals.setdefault(key, Counter()).update(s["ended_by"])
        totals[key]["fills"] += s["fills"]
        totals[key]["below"] += s["limit_below_target"]
    lines = []
    for (variant, rule), t in totals.items():
        n = t["fills"]
        lim, tim = t.get("volume_limit", 0), t.get("time_limit", 0)
        below = t.get("below", 0)
        lines.append(
            f"- {variant}, stop rule {rule}: {lim} of {n} fills "
            f"({100 * lim / n if n else math.nan:.1f} %) ended at the safety limit "
            f"({_LIMIT_ML:g} ml commanded; {below} of them with the cup still below Ve, {lim - below} with "
            f"the cup at or past Ve: {_read_low(rule)}), "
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
        runs = cell_runs(c)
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
        "`interval`: the lower end of the checkpoint's interval reaches Ve"
        + (
            f"; `lead` (ours): the estimate plus the commanded flow times the pump chain's "
            f"dead time ({s['stop_lead_s']:.2f} s: off latency, spin-down, free fall, half a "
            "tactile period) reaches Ve"
            if s.get("lead")
            else ""
        )
        + (
            f"; `confirm` (ours): the estimate reaches Ve on {s['stop_confirm']} consecutive "
            "tactile steps (the first step to reach it is the one whose noise carried it over); "
            "`confirm-lead`: both."
            if s.get("confirm")
            else "."
        )
        + (
            " The grasp controller is off in these fills: the pump controller alone, no grip "
            "change during a fill."
            if s.get("grasp_controller") is False
            else ""
        ),
        "",
        *fill_table(fills, grasp_controller=s.get("grasp_controller") is not False),
        "",
        *endings_lines(fills),
        *_missing_lines(record, "fill"),
    ]


def _missing_lines(record: dict[str, Any], kind: str) -> list[str]:
    """A line naming the planned cells of ``kind`` this record holds no result for."""
    missing = [n for n in record.get("missing", []) if n.startswith("grasp-") == (kind == "grasp")]
    if not missing:
        return []
    return [
        f"- Not run (the run ended before them): {len(missing)} planned "
        + ("cell, " if len(missing) == 1 else "cells, ")
        + ", ".join(f"`{n}`" for n in missing)
        + "."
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
