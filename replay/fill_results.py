"""What a closed-loop fill did and what the rig measured: :class:`FillRun`, and the summary
of a variant's runs (:func:`summarise`).

The paper's error is ``E = |Ve - Vg|``: ``Ve`` the expected volume (the target), ``Vg`` the
volume in the cup after the pump stopped. A run of the grasp-adjustment evaluation succeeds
when the cup neither slipped nor deformed excessively from the start of the fill to the release.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from replay.player import ground_truth_at, ground_truth_series
from schemas import topics as T
from schemas.errors import LogError
from schemas.log import open_log
from schemas.messages import TactileFrame, TrialEvent

if TYPE_CHECKING:
    from rigs.rig import Rig

TACTILE_PERIOD_S = 0.1
"""The tactile period (10 Hz) a fill with fewer than two steps is measured against, s."""


class StepTimer:
    """The fill hook (``(rig, log_time_ns, frame) -> done``) with each call's wall time.

    A call is one closed-loop step: the estimate, the controllers' decision and the commands it
    sends. A step that took longer than the tactile period (the median interval between the
    fill's tactile frames, log time) is a missed period: the next frame arrived before the
    command could act on this one. The simulated rig's clock does not move while the hook runs
    (``realtime=False``), so the count is of wall time against the period, not of the log.
    """

    def __init__(self, hook: Callable[[Rig, int, TactileFrame], bool]) -> None:
        self.hook = hook
        self.wall_ns: list[int] = []
        self.log_time_ns: list[int] = []

    def __call__(self, rig: Rig, log_time_ns: int, frame: TactileFrame) -> bool:
        t0 = time.perf_counter_ns()
        try:
            return self.hook(rig, log_time_ns, frame)
        finally:
            self.wall_ns.append(time.perf_counter_ns() - t0)
            self.log_time_ns.append(log_time_ns)

    @property
    def period_s(self) -> float:
        """The fill's tactile period, s (:data:`TACTILE_PERIOD_S` with fewer than two steps)."""
        if len(self.log_time_ns) < 2:
            return TACTILE_PERIOD_S
        gaps = np.diff(np.asarray(self.log_time_ns, dtype=np.int64))
        gaps = gaps[gaps > 0]
        return float(np.median(gaps.astype(np.float64))) / 1e9 if gaps.size else TACTILE_PERIOD_S

    @property
    def missed_periods(self) -> int:
        limit = self.period_s * 1e9
        return sum(w > limit for w in self.wall_ns)

    def step_ms(self) -> dict[str, float | None]:
        """p50, p99 and the largest step wall time, ms (None without steps)."""
        if not self.wall_ns:
            return {"p50": None, "p99": None, "max": None}
        ms = np.asarray(self.wall_ns, dtype=np.float64) / 1e6
        p50, p99 = np.percentile(ms, [50, 99])
        return {"p50": float(p50), "p99": float(p99), "max": float(ms.max())}


@dataclass(slots=True)
class FillRun:
    """One closed-loop fill: what the controller did and what the rig measured.

    The paper's error is ``E = |Ve - Vg|``: ``Ve`` the expected volume (the target), ``Vg`` the
    volume in the cup after the pump stopped (:attr:`error_ml`). The estimate's own error at
    the stop is separate (:attr:`estimate_error_at_stop_ml`): the volume the controller acted
    on against the log's ground truth at the frame that stopped the pump.
    """

    path: Path
    status: str
    target_ml: float
    """Ve: the expected volume."""
    stop_estimate_ml: float | None
    """The volume the controller acted on when it stopped the pump (None: it never did)."""
    final_ml: float | None
    """Vg: the volume in the cup after the pump stopped, at the end of the trial."""
    slips: int
    deformations: int
    fill_stop: str
    grasp_controller: bool
    filtered: bool
    flow_ml_s: float | None
    plan_changes: list[str] = field(default_factory=list)
    reason: str = ""
    """Why a trial that did not complete ended (the device or write error, the interrupt), or
    why a complete one's pump was stopped before the controller reached the target (a safety
    stop or a limit)."""
    final_source: str = ""
    """Where Vg comes from: ``rig`` (the trial outcome's measured volume: the simulator's exact
    one), ``log`` (the log's last ground-truth sample), "" (none)."""
    stop_ground_truth_ml: float | None = None
    """The log's ground truth at the frame whose estimate stopped the pump."""
    stop_low_ml: float | None = None
    """The checkpoint's interval around the stop volume (None: no interval, or no stop)."""
    stop_high_ml: float | None = None
    stop_rule: str = "estimate"
    baseline_frames: int = 0
    """Approach-phase tactile frames of the grasp's pre-contact baseline."""
    camera: bool = True
    """The rig recorded camera frames."""
    steps: int = 0
    """Closed-loop steps (tactile frames of the fill the hook ran on)."""
    missed_periods: int = 0
    """Steps whose estimate + decision took longer than the tactile period (:class:`StepTimer`)."""
    period_s: float = TACTILE_PERIOD_S
    """The tactile period the steps were measured against, s."""
    step_ms: dict[str, float | None] = field(default_factory=dict)
    """Wall time of a step: ``p50``, ``p99``, ``max``, ms."""

    def timed(self, timer: StepTimer) -> FillRun:
        """This run with ``timer``'s steps, missed periods and step times."""
        self.steps = len(timer.wall_ns)
        self.missed_periods = timer.missed_periods
        self.period_s = timer.period_s
        self.step_ms = timer.step_ms()
        return self

    @property
    def error_ml(self) -> float | None:
        """The paper's E = |Ve - Vg|: the target against the volume in the cup at the end."""
        return None if self.final_ml is None else abs(self.target_ml - self.final_ml)

    @property
    def overshoot_ml(self) -> float | None:
        """Vg - target: how far the fill ended from what was asked, with its sign."""
        return None if self.final_ml is None else self.final_ml - self.target_ml

    @property
    def estimate_error_at_stop_ml(self) -> float | None:
        """|stop volume - ground truth then|: how wrong the estimate was when it stopped the
        pump (what flows after the stop is not its error)."""
        if self.stop_estimate_ml is None or self.stop_ground_truth_ml is None:
            return None
        return abs(self.stop_estimate_ml - self.stop_ground_truth_ml)

    @property
    def estimate_minus_truth_at_stop_ml(self) -> float | None:
        """stop volume - ground truth then, signed. The first frame whose estimate reaches the
        target is the one whose noise carried it over, so without the filter this is positive
        on average even for an unbiased estimator (docs/results.md)."""
        if self.stop_estimate_ml is None or self.stop_ground_truth_ml is None:
            return None
        return self.stop_estimate_ml - self.stop_ground_truth_ml

    @property
    def after_stop_ml(self) -> float | None:
        """Vg - ground truth at the stopping frame: what reached the cup after the pump was told
        to stop (the pump chain's dead time times the flow, plus the time from the truth's
        sample to the frame); divided by the flow, plus half a tactile period, it is the lead
        ``--stop-lead-s`` wants."""
        if self.final_ml is None or self.stop_ground_truth_ml is None:
            return None
        return self.final_ml - self.stop_ground_truth_ml

    @property
    def truth_in_interval_at_stop(self) -> bool | None:
        if self.stop_low_ml is None or self.stop_high_ml is None:
            return None
        if self.stop_ground_truth_ml is None:
            return None
        return self.stop_low_ml <= self.stop_ground_truth_ml <= self.stop_high_ml

    @property
    def grasp_ok(self) -> bool:
        return self.status == "complete" and self.slips == 0 and self.deformations == 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "log": str(self.path),
            "status": self.status,
            "target_ml": self.target_ml,
            "final_ml": self.final_ml,
            "final_source": self.final_source,
            "error_ml": self.error_ml,
            "overshoot_ml": self.overshoot_ml,
            "stop_rule": self.stop_rule,
            "stop_estimate_ml": self.stop_estimate_ml,
            "stop_ground_truth_ml": self.stop_ground_truth_ml,
            "estimate_error_at_stop_ml": self.estimate_error_at_stop_ml,
            "estimate_minus_truth_at_stop_ml": self.estimate_minus_truth_at_stop_ml,
            "after_stop_ml": self.after_stop_ml,
            "stop_low_ml": self.stop_low_ml,
            "stop_high_ml": self.stop_high_ml,
            "truth_in_interval_at_stop": self.truth_in_interval_at_stop,
            "slips": self.slips,
            "deformations": self.deformations,
            "fill_stop": self.fill_stop,
            "grasp_controller": self.grasp_controller,
            "filter": self.filtered,
            "flow_ml_s": self.flow_ml_s,
            "plan_changes": self.plan_changes,
            "baseline_frames": self.baseline_frames,
            "camera": self.camera,
            "steps": self.steps,
            "missed_periods": self.missed_periods,
            "period_ms": self.period_s * 1e3,
            "step_ms": self.step_ms,
            "reason": self.reason,
        }


def event_counts(path: Path, *, since_ns: int | None) -> tuple[int, int]:
    """SLIP and DEFORMATION events in a log at or after ``since_ns``."""
    slips = deformations = 0
    for m in open_log(path, allow_truncated=True).messages([T.EVENTS]):
        if since_ns is not None and m.log_time_ns < since_ns:
            continue
        if m.message.kind == TrialEvent.SLIP:
            slips += 1
        elif m.message.kind == TrialEvent.DEFORMATION:
            deformations += 1
    return slips, deformations


def log_ground_truth(path: Path, stop_ns: int | None) -> tuple[float | None, float | None]:
    """(ground truth at ``stop_ns``, the last finite ground-truth sample) from a fill's log."""
    try:
        times, volumes = ground_truth_series(open_log(path, allow_truncated=True))
    except LogError:
        return None, None
    ok = np.isfinite(volumes)
    times, volumes = times[ok], volumes[ok]
    if not times.size:
        return None, None
    at_stop = None
    if stop_ns is not None:
        value = float(ground_truth_at(np.asarray([stop_ns]), times, volumes)[0])
        at_stop = None if math.isnan(value) else value
    return at_stop, float(volumes[-1])


def _stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"mean": None, "sd": None, "min": None, "max": None, "n": 0}
    return {
        "mean": statistics.fmean(values),
        "sd": statistics.stdev(values) if len(values) > 1 else 0.0,
        "min": min(values),
        "max": max(values),
        "n": len(values),
    }


def summarise(runs: list[FillRun]) -> dict[str, Any]:
    """Over a list of runs of one variant: the paper's E = |Ve - Vg| (``error_ml``, over every
    run whose final volume is known, however its fill ended), the signed ``overshoot_ml``
    (Vg - target), the estimate's error at the stop (``estimate_error_at_stop_ml``, over the
    runs the controller stopped; ``estimate_minus_truth_at_stop_ml`` signed), what reached the
    cup after the stop (``after_stop_ml``, and as seconds of the commanded flow,
    ``after_stop_s``), how often the ground truth lay in the interval at the stop,
    slips, deformations, the grasp success rate, and the closed-loop steps and missed periods
    (steps slower than the tactile period) of all runs."""
    errors = [r.error_ml for r in runs if r.error_ml is not None]
    overshoot = [r.overshoot_ml for r in runs if r.overshoot_ml is not None]
    at_stop = [r.estimate_error_at_stop_ml for r in runs]
    signed = [r.estimate_minus_truth_at_stop_ml for r in runs]
    after = [r.after_stop_ml for r in runs]
    after_s = [
        r.after_stop_ml / r.flow_ml_s
        for r in runs
        if r.after_stop_ml is not None and r.flow_ml_s is not None and r.flow_ml_s > 0
    ]
    inside = [r.truth_in_interval_at_stop for r in runs if r.truth_in_interval_at_stop is not None]
    ok = [r.grasp_ok for r in runs]
    return {
        "runs": len(runs),
        "complete": sum(r.status == "complete" for r in runs),
        "error_ml": _stats(errors),
        "overshoot_ml": _stats(overshoot),
        "estimate_error_at_stop_ml": _stats([v for v in at_stop if v is not None]),
        "estimate_minus_truth_at_stop_ml": _stats([v for v in signed if v is not None]),
        "after_stop_ml": _stats([v for v in after if v is not None]),
        "after_stop_s": _stats(after_s),
        "truth_in_interval_at_stop": (sum(inside) / len(inside)) if inside else None,
        "slips": sum(r.slips for r in runs),
        "deformations": sum(r.deformations for r in runs),
        "runs_with_slip": sum(r.slips > 0 for r in runs),
        "runs_with_deformation": sum(r.deformations > 0 for r in runs),
        "grasp_success_rate": (sum(ok) / len(ok)) if ok else math.nan,
        "steps": sum(r.steps for r in runs),
        "missed_periods": sum(r.missed_periods for r in runs),
        "stopped_by": {
            k: sum(r.fill_stop == k for r in runs) for k in sorted({r.fill_stop for r in runs})
        },
    }


def run_line(trial_id: str, run: FillRun) -> str:
    def f(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.1f}"

    interval = ""
    if run.stop_low_ml is not None and run.stop_high_ml is not None:
        interval = f" [{run.stop_low_ml:.1f}, {run.stop_high_ml:.1f}]"
    return (
        f"{trial_id}: {run.status}, stopped by {run.fill_stop or 'n/a'}; target {f(run.target_ml)}"
        f" ml, Vg {f(run.final_ml)} ml (E {f(run.error_ml)} ml); estimate at the stop "
        f"{f(run.stop_estimate_ml)}{interval} ml against {f(run.stop_ground_truth_ml)} ml "
        f"(error {f(run.estimate_error_at_stop_ml)} ml); slips {run.slips}, "
        f"deformation {run.deformations}; missed periods {run.missed_periods}/{run.steps}"
        + (f"; {run.reason}" if run.reason else "")
    )
