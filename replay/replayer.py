"""Replaying one log: estimator and controllers at every tactile step, views and a summary.

:func:`replay_log` drives :func:`replay.player.play` through a :class:`replay.pipeline.Pipeline`,
hands every message and decision to an optional :class:`replay.views.ReplayView` and an optional
estimate log (``--out``), and returns a :class:`ReplayResult` whose :meth:`ReplayResult.summary`
is what ``vt-replay`` prints:

- MAE of the estimate (and of the filtered volume) against ground truth over the stable part of
  the grasp, as the dataset defines it (:func:`schemas.events.stable_window` and
  :func:`schemas.events.stable_mask`: from :data:`schemas.events.SETTLE_S` after the first
  hold/fill phase to release, in a hold or fill phase);
- when the pump controller would have stopped the pump, the volume it acted on then (and the
  checkpoint's interval around it), the ground-truth volume then, against the target;
- the grasp-plan changes;
- estimator latency p50 / p99 (in a batched replay, each estimate's share of its network call:
  a throughput, not the closed loop's latency) and the real-time factor (log seconds per wall
  second).

Offline, a replay runs the network on batches of steps (:data:`BATCH_STEPS`): the log is read in
one pass, each step prepared in log order (:meth:`replay.pipeline.Pipeline.prepare`), the
estimates of a batch made in one call, then the filter and the controllers decide step by step
in log order. Every step's inputs are the ones :meth:`replay.pipeline.Pipeline.step` gives the
closed loop, so the estimates and decisions are those of a replay one step at a time (to float
precision of the batched arithmetic).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from recorder.view import CLASS_PROBS, GRIP_FORCE, PUMP
from recorder.writer import TrialWriter
from replay.pipeline import Decision, Pipeline, StepInputs
from replay.player import Step, ground_truth_at, play
from replay.views import ReplayView
from schemas import topics as T
from schemas.events import SETTLE_NS, EventMark, stable_mask, stable_window
from schemas.log import LogMessage, TrialLog
from schemas.messages import VolumeEstimate


def estimate_message(decision: Decision, *, model_id: str) -> VolumeEstimate:
    """The ``/estimate/volume`` message for one decision (replay and closed loop alike)."""
    est = decision.estimate
    return VolumeEstimate(
        input_time_ns=decision.step.time_ns,
        volume_ml=est.volume_ml,
        filtered_volume_ml=decision.filtered_ml,
        class_probabilities=[] if est.class_probabilities is None else est.class_probabilities,
        model_id=model_id,
        latency_ns=est.latency_ns,
        low_ml=est.low_ml,
        high_ml=est.high_ml,
        novelty=est.novelty,
        novel=est.novel,
    )


@dataclass(slots=True)
class ReplayResult:
    trial_id: str
    model_id: str
    target_ml: float | None
    filtered: bool
    times_ns: np.ndarray
    estimate_ml: np.ndarray
    filtered_ml: np.ndarray
    ground_truth_ml: np.ndarray
    """Ground truth interpolated at each step's time (NaN where the log has none)."""
    stable: np.ndarray
    """True for steps in the stable part of the grasp."""
    latency_ns: np.ndarray
    pump_command: list[bool | None]
    stop_time_ns: int | None
    stop_estimate_ml: float | None
    plan_changes: list[dict[str, Any]] = field(default_factory=list)
    log_span_s: float = 0.0
    wall_s: float = 0.0
    low_ml: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """The checkpoint's interval around each step's estimate (NaN without one)."""
    high_ml: np.ndarray = field(default_factory=lambda: np.zeros(0))
    stop_low_ml: float | None = None
    stop_high_ml: float | None = None
    stop_rule: str = "estimate"
    stop_lead_s: float = 0.0
    stop_confirm: int = 1
    interval_ml: float | None = None
    interval_level: float | None = None
    tactile_input: str | None = None
    baseline_frames: int = 0
    baseline_short: bool = False
    batch: int = 1
    """Estimator steps per network call (1: one step at a time)."""
    novelty: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Each step's novelty score (NaN: not estimated, or no novelty calibration)."""
    novel: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    """Each step's novelty flag."""
    guard_stop: str | None = None
    """Why the pour's guard would have stopped the pump (:mod:`replay.safety`), or None."""
    guard_stop_time_ns: int | None = None
    skins: tuple[str, ...] = ()
    """The log's skin ids (its tactile frames' ``sensor_id``)."""

    def novel_fraction(self) -> float | None:
        """Share of the stable estimated steps flagged as novel (None: none, or no calibration)."""
        if self.novelty.shape != self.estimate_ml.shape:
            return None
        mask = self.stable & np.isfinite(self.novelty)
        return float(np.mean(self.novel[mask])) if mask.any() else None

    @property
    def stop_ground_truth_ml(self) -> float | None:
        if self.stop_time_ns is None:
            return None
        i = int(np.searchsorted(self.times_ns, self.stop_time_ns))
        value = float(self.ground_truth_ml[i]) if i < len(self.times_ns) else math.nan
        return None if math.isnan(value) else value

    def mae(self, values: np.ndarray) -> float | None:
        mask = self.stable & np.isfinite(values) & np.isfinite(self.ground_truth_ml)
        if not mask.any():
            return None
        return float(np.mean(np.abs(values[mask] - self.ground_truth_ml[mask])))

    def coverage(self) -> float | None:
        """Share of the stable steps whose ground truth lies in the estimate's interval."""
        if self.low_ml.shape != self.estimate_ml.shape:
            return None
        mask = self.stable & np.isfinite(self.low_ml) & np.isfinite(self.ground_truth_ml)
        if not mask.any():
            return None
        gt = self.ground_truth_ml[mask]
        return float(np.mean((self.low_ml[mask] <= gt) & (gt <= self.high_ml[mask])))

    def summary(self) -> dict[str, Any]:
        lat_ms = self.latency_ns[self.latency_ns > 0] / 1e6
        gt_stop = self.stop_ground_truth_ml
        stop_est = self.stop_estimate_ml
        return {
            "trial_id": self.trial_id,
            "model_id": self.model_id,
            "steps": len(self.times_ns),
            "stable_steps": int(self.stable.sum()),
            "filter": self.filtered,
            "mae_ml": self.mae(self.estimate_ml),
            "filtered_mae_ml": self.mae(self.filtered_ml) if self.filtered else None,
            "target_ml": self.target_ml,
            "stop_time_s": None
            if self.stop_time_ns is None
            else (self.stop_time_ns - int(self.times_ns[0])) / 1e9,
            "stop_rule": self.stop_rule,
            "stop_lead_s": self.stop_lead_s,
            "stop_confirm": self.stop_confirm,
            "stop_estimate_ml": stop_est,
            "stop_low_ml": self.stop_low_ml,
            "stop_high_ml": self.stop_high_ml,
            "stop_ground_truth_ml": gt_stop,
            "stop_ground_truth_minus_target_ml": None
            if gt_stop is None or self.target_ml is None
            else gt_stop - self.target_ml,
            "estimate_error_at_stop_ml": None
            if gt_stop is None or stop_est is None
            else abs(stop_est - gt_stop),
            "interval_ml": self.interval_ml,
            "interval_level": self.interval_level,
            "interval_coverage": self.coverage(),
            "novel_fraction": self.novel_fraction(),
            "skins": list(self.skins),
            "guard_stop": self.guard_stop,
            "guard_stop_time_s": None
            if self.guard_stop_time_ns is None
            else (self.guard_stop_time_ns - int(self.times_ns[0])) / 1e9,
            "tactile_input": self.tactile_input,
            "baseline_frames": self.baseline_frames,
            "baseline_short": self.baseline_short,
            "plan_changes": self.plan_changes,
            "latency_ms": {
                "p50": float(np.percentile(lat_ms, 50)) if lat_ms.size else None,
                "p99": float(np.percentile(lat_ms, 99)) if lat_ms.size else None,
            },
            "batch": self.batch,
            "log_span_s": self.log_span_s,
            "wall_s": self.wall_s,
            "realtime_factor": self.log_span_s / self.wall_s if self.wall_s > 0 else None,
        }


def show_decision(view: ReplayView, decision: Decision, *, target_ml: float | None) -> None:
    """The estimator's and controllers' part of one step in the view."""
    t = decision.step.time_ns
    est = decision.estimate
    if decision.estimated:
        view.scalar("/volume/estimate", t, est.volume_ml)
    if math.isfinite(est.low_ml) and math.isfinite(est.high_ml):
        view.scalar("/volume/interval_low", t, est.low_ml)
        view.scalar("/volume/interval_high", t, est.high_ml)
    if math.isfinite(decision.filtered_ml):
        view.scalar("/volume/filtered", t, decision.filtered_ml)
    if target_ml is not None:
        view.scalar("/volume/target", t, target_ml)
    if decision.pump_command is not None:
        view.scalar(PUMP, t, 1.0 if decision.pump_command else 0.0)
    if decision.plan is not None:
        view.scalar(GRIP_FORCE, t, decision.plan.force_n)
    if est.class_probabilities is not None:
        view.class_probabilities(CLASS_PROBS, t, est.class_probabilities)
    if decision.estimate.latency_ns:
        view.scalar("/estimator/latency_ms", t, decision.estimate.latency_ns / 1e6)
    if math.isfinite(est.novelty):
        view.scalar("/estimator/novelty", t, est.novelty)
        view.scalar("/estimator/novel", t, 1.0 if est.novel else 0.0)


BATCH_STEPS = 128
"""Estimator steps per network call in an offline replay (``vt-replay --batch``'s default):
at 64 px the network's throughput still grows to here (batch 32: 642 img/s, 128: 818 on 2
cores) and so does the replay's (docs/benchmarks.md); at 224 px it is flat from 32 on."""
_PENDING_MESSAGES = 4096
"""Messages held back at most while a batch fills (the approach's steps, which the estimator does
not run at, would otherwise all wait for the first held step)."""


@dataclass(slots=True)
class _Collected:
    """What one pass over the log gathers: the steps and decisions, ground truth, events, and
    what the view and the estimate log are given, in log order."""

    pipeline: Pipeline
    view: ReplayView | None
    writer: TrialWriter | None
    steps: list[Step] = field(default_factory=list)
    decisions: list[Decision] = field(default_factory=list)
    gt_times: list[int] = field(default_factory=list)
    gt_ml: list[float] = field(default_factory=list)
    events: list[EventMark] = field(default_factory=list)
    last_ml: float = 0.0
    skins: set[str] = field(default_factory=set)

    def message(self, item: LogMessage) -> None:
        if item.topic == T.TACTILE:
            self.skins.add(item.message.sensor_id)
        elif item.topic == T.GROUND_TRUTH:
            self.gt_times.append(item.log_time_ns)
            self.gt_ml.append(item.message.volume_ml)
        elif item.topic == T.EVENTS:
            self.events.append(EventMark.of(item.log_time_ns, item.message))
        if self.view is not None:
            self.view.raw(item.topic, item.log_time_ns, item.message, at_ml=self.last_ml)

    def decision(self, decision: Decision) -> None:
        self.steps.append(decision.step)
        self.decisions.append(decision)
        if math.isfinite(decision.control_ml):
            self.last_ml = decision.control_ml
        if self.view is not None:
            show_decision(self.view, decision, target_ml=self.pipeline.target_ml)
        if self.writer is not None and decision.estimated:
            self.writer.write(
                T.ESTIMATE,
                estimate_message(decision, model_id=self.pipeline.estimator.model_id),
                log_time_ns=decision.step.time_ns,
            )

    def flush(self, pending: list[tuple[LogMessage, StepInputs | None]]) -> None:
        """The held-back messages in log order, their steps' estimates made in one call."""
        prepared = [inputs for _, inputs in pending if inputs is not None]
        estimates = iter(self.pipeline.estimate_batch(prepared))
        for item, inputs in pending:
            self.message(item)
            if inputs is not None:
                self.decision(self.pipeline.decide(inputs, next(estimates)))
        pending.clear()


def replay_log(
    log: TrialLog,
    pipeline: Pipeline,
    *,
    view: ReplayView | None = None,
    writer: TrialWriter | None = None,
    realtime: bool = False,
    batch: int = BATCH_STEPS,
) -> ReplayResult:
    """Run ``pipeline`` over every tactile step of ``log``; see the module docstring.

    One pass over the log. ``batch``: the estimates of up to this many steps the estimator runs
    at are made in one network call (:meth:`Pipeline.estimate_batch`), then the filter and the
    controllers decide on them step by step in log order; the view and the estimate log get
    every message and decision in log order as before. ``batch=1``, and always with
    ``realtime`` (paced to the log's clock, each decision when its step is logged): one
    :meth:`Pipeline.step` per step, as the closed loop runs it.
    """
    if batch < 1:
        raise ValueError(f"batch {batch}: at least 1 step")
    one_by_one = realtime or batch == 1
    run = _Collected(pipeline, view, writer)
    pending: list[tuple[LogMessage, StepInputs | None]] = []
    waiting = 0
    wall0 = time.perf_counter()
    if view is not None:
        view.set_origin(log.start_time_ns)
    for item, step in play(log, realtime=realtime, grip_window_s=pipeline.estimator.grip_window_s):
        if one_by_one:
            run.message(item)
            if step is not None:
                run.decision(pipeline.step(step))
            continue
        inputs = None if step is None else pipeline.prepare(step)
        pending.append((item, inputs))
        waiting += inputs is not None and inputs.runs
        if waiting >= batch or len(pending) >= _PENDING_MESSAGES:
            run.flush(pending)
            waiting = 0
    run.flush(pending)
    if view is not None:
        view.hold_states(log.end_time_ns)
        view.flush_columns()
    wall_s = time.perf_counter() - wall0
    steps, decisions = run.steps, run.decisions

    times = np.asarray([s.time_ns for s in steps], dtype=np.int64)
    gt_t = np.asarray(run.gt_times, dtype=np.int64)
    gt_ml = np.asarray(run.gt_ml, dtype=np.float64)
    phases = np.asarray([s.phase for s in steps], dtype=object)
    stable = stable_mask(stable_window(run.events, settle_ns=SETTLE_NS), times, phases)
    pump = pipeline.pump
    est = pipeline.estimator
    changes = [
        {
            "time_s": (t - int(times[0])) / 1e9 if times.size else 0.0,
            "plan": p.name,
            "force_n": p.force_n,
        }
        for t, p in pipeline.grasp.changes
    ]
    return ReplayResult(
        trial_id=log.metadata.trial_id,
        model_id=pipeline.estimator.model_id,
        target_ml=pipeline.target_ml,
        filtered=pipeline.filter_config is not None,
        times_ns=times,
        estimate_ml=np.asarray([d.estimate.volume_ml for d in decisions], dtype=np.float64),
        filtered_ml=np.asarray([d.filtered_ml for d in decisions], dtype=np.float64),
        ground_truth_ml=ground_truth_at(times, gt_t, gt_ml),
        stable=stable,
        latency_ns=np.asarray([d.estimate.latency_ns for d in decisions], dtype=np.int64),
        pump_command=[d.pump_command for d in decisions],
        stop_time_ns=None if pump is None else pump.stop_time_ns,
        stop_estimate_ml=None if pump is None else pump.stopped_at_ml,
        plan_changes=changes,
        log_span_s=(log.end_time_ns - log.start_time_ns) / 1e9,
        wall_s=wall_s,
        low_ml=np.asarray([d.estimate.low_ml for d in decisions], dtype=np.float64),
        high_ml=np.asarray([d.estimate.high_ml for d in decisions], dtype=np.float64),
        stop_low_ml=None if pump is None else pump.stopped_at_low_ml,
        stop_high_ml=None if pump is None else pump.stopped_at_high_ml,
        stop_rule=pipeline.stop_rule,
        stop_lead_s=pipeline.stop_lead_s,
        stop_confirm=pipeline.stop_confirm,
        interval_ml=est.interval_ml,
        interval_level=est.interval_level,
        tactile_input=est.info.tactile_input if est.uses_tactile else None,
        baseline_frames=pipeline.baseline.frames,
        baseline_short=pipeline.baseline.short,
        batch=1 if one_by_one else batch,
        novelty=np.asarray([d.estimate.novelty for d in decisions], dtype=np.float64),
        novel=np.asarray([d.estimate.novel for d in decisions], dtype=bool),
        guard_stop=next((d.guard_stop.reason for d in decisions if d.guard_stop), None),
        guard_stop_time_ns=next((d.step.time_ns for d in decisions if d.guard_stop), None),
        skins=tuple(sorted(run.skins)),
    )
