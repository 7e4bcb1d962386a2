"""Closed-loop fills: the replay pipeline driving a rig's pump and gripper, recorded as logs.

:class:`ClosedLoop` is the protocol's fill hook (:data:`recorder.protocol.FillController`): the
protocol calls it on every tactile frame of the fill phase, on its own thread, as soon as the
frame is published. It builds the same :class:`replay.player.Step` the player builds from a log
(the frame, the newest camera frame, pump state and measured grip force published before it),
runs the same :class:`replay.pipeline.Pipeline`, publishes the estimate on ``/estimate/volume``, switches the
pump off through ``set_pump(..., source="pump_controller")`` when eq. 4.1 says so, and sends a
grasp plan change as a ``GripperCommand`` with source ``grasp_controller`` and the plan's name.
The command leaves within the call that received the frame, so it reaches the pump before the
next tactile frame (one period, 100 ms at 10 Hz) whenever the estimator's latency is below that.
Before the fill, the loop also listens to what the rig publishes (:meth:`ClosedLoop.sink`, a
subscribed sink): the tactile frames of the approach, in the phase their log time falls in, go
to :meth:`Pipeline.observe`, which collects the grasp's pre-contact baseline from them as a
replay of the log would.

Every fill is recorded through :func:`recorder.session.record_trial`: an ordinary trial log,
which ``vt-check``, ``vt-label`` and ``vt-replay`` read like any other.

The grasp-adjustment evaluation (the paper's +8 % manipulation success) runs fills followed by a
manipulation move (:func:`carry`: after the fill, the arm carries the cup and brings it
back while it is held) with and without the grasp controller; a run succeeds when the cup neither
slipped nor deformed excessively from the start of the fill to the release.
"""

from __future__ import annotations

import bisect
import math
import statistics
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf.message import Message

from recorder.protocol import (
    Manipulation,
    ProtocolResult,
    command_gripper,
    run_trial,
    set_pump,
)
from recorder.session import RecordingConfig, TrialResult, record_trial
from replay.controllers import GraspPlans, grasp_plans_from_config
from replay.estimator import Estimator
from replay.filters import FilterConfig
from replay.pipeline import FILL_PHASE, Decision, Pipeline
from replay.player import Step, ground_truth_at, ground_truth_series
from replay.replayer import estimate_message
from rigs.rig import Rig, TrialSpec
from schemas import topics as T
from schemas.errors import ConfigError, LogError
from schemas.log import open_log
from schemas.messages import (
    CompressedImage,
    GripperState,
    PumpState,
    TactileFrame,
    TrialEvent,
)

PUMP_SOURCE = "pump_controller"
GRASP_SOURCE = "grasp_controller"
GRIP_SPEED_M_S = 0.02
"""Speed of a grasp-plan change (the gripper's slowest: a force change, not a motion)."""


@dataclass(frozen=True, slots=True)
class _Context:
    """What had been published before one tactile frame."""

    camera: tuple[int, CompressedImage] | None
    pump: tuple[bool, float]
    """(on, commanded flow ml/s)."""
    grip_force_n: float


class ClosedLoop:
    """The fill hook for one trial. ``grasp``: send grasp-plan changes to the gripper.

    Subscribe :meth:`sink` to the rig for the trial: it follows what the rig publishes, in the
    order it publishes it (the order the log records), so that each fill step gets the camera
    frame, pump state and grip force published *before* its tactile frame, as the player gives
    them when the log is replayed (the simulator publishes a step's gripper state just after
    its tactile frame: the newest state when the hook runs is one the player's step never
    sees), and the approach's frames reach :meth:`Pipeline.observe`.
    """

    _CONTEXTS_KEPT = 64
    """Tactile frames whose context is kept for the hook (it takes each frame's soon)."""

    def __init__(self, pipeline: Pipeline, *, grasp: bool = True) -> None:
        self.pipeline = pipeline
        self.grasp = grasp
        self.decisions: list[Decision] = []
        self.index = 0
        self.observed = 0
        """Tactile frames before the fill handed to :meth:`Pipeline.observe`."""
        self.stop_command_ns: int | None = None
        """Rig time at which the stop command was sent."""
        self._phase_times: list[int] = []
        self._phases: list[str] = []
        self._camera: tuple[int, CompressedImage] | None = None
        self._pump = (False, 0.0)
        self._grip_force = math.nan
        self._contexts: dict[int, _Context] = {}
        self._lock = threading.Lock()

    def phase_at(self, log_time_ns: int) -> tuple[str, int | None]:
        """The phase in force at ``log_time_ns`` and the log time of its event (the newest
        phase event published so far at or before it), ``("", None)`` before any."""
        with self._lock:
            i = bisect.bisect_right(self._phase_times, log_time_ns)
            return (self._phases[i - 1], self._phase_times[i - 1]) if i else ("", None)

    def sink(self, topic: str, log_time_ns: int, publish_time_ns: int, message: Message) -> None:
        """A rig sink (:data:`rigs.rig.Sink`): phase events, the newest camera frame, pump
        state and grip force, and each tactile frame's context; a tactile frame before the fill
        also becomes a step for :meth:`Pipeline.observe` (the fill's frames reach the hook)."""
        if topic == T.EVENTS and isinstance(message, TrialEvent):
            if message.kind == TrialEvent.PHASE:
                with self._lock:
                    i = bisect.bisect_right(self._phase_times, log_time_ns)
                    self._phase_times.insert(i, log_time_ns)
                    self._phases.insert(i, message.phase)
            return
        if topic == T.CAMERA and isinstance(message, CompressedImage):
            with self._lock:
                self._camera = (log_time_ns, message)
            return
        if topic == T.PUMP_STATE and isinstance(message, PumpState):
            with self._lock:
                self._pump = (bool(message.on), float(message.commanded_flow_ml_s))
            return
        if topic == T.GRIPPER_STATE and isinstance(message, GripperState):
            with self._lock:
                self._grip_force = float(message.force_n)
            return
        if topic != T.TACTILE or not isinstance(message, TactileFrame):
            return
        with self._lock:
            self._contexts[log_time_ns] = _Context(self._camera, self._pump, self._grip_force)
            while len(self._contexts) > self._CONTEXTS_KEPT:
                del self._contexts[next(iter(self._contexts))]
        phase, since = self.phase_at(log_time_ns)
        if phase == FILL_PHASE or self.decisions or self.pipeline.baseline.final:
            return
        flux = np.asarray(message.flux_ut, dtype=np.float32)
        if flux.shape != (27,):
            return
        self.pipeline.observe(
            Step(
                index=-1,
                time_ns=log_time_ns,
                tactile_ut=flux,
                image=None,
                image_time_ns=None,
                pump_on=False,
                flow_ml_s=0.0,
                phase=phase,
                phase_since_ns=since,
            )
        )
        self.observed += 1

    def _context(self, rig: Rig, log_time_ns: int) -> _Context:
        """What was published before the tactile frame at ``log_time_ns``: from :meth:`sink`,
        or (not subscribed) the rig's newest samples."""
        with self._lock:
            ctx = self._contexts.pop(log_time_ns, None)
        if ctx is not None:
            return ctx
        camera = rig.latest(T.CAMERA)
        pump = rig.latest(T.PUMP_STATE)
        grip = rig.latest(T.GRIPPER_STATE)
        return _Context(
            (camera[0], camera[1])
            if camera is not None and isinstance(camera[1], CompressedImage)
            else None,
            (pump[1].on, pump[1].commanded_flow_ml_s)
            if pump is not None and isinstance(pump[1], PumpState)
            else (False, 0.0),
            float(grip[1].force_n)
            if grip is not None and isinstance(grip[1], GripperState)
            else math.nan,
        )

    def __call__(self, rig: Rig, log_time_ns: int, frame: TactileFrame) -> bool:
        ctx = self._context(rig, log_time_ns)
        image, image_time = None, None
        if ctx.camera is not None:
            image, image_time = bytes(ctx.camera[1].data), ctx.camera[0]
        step = Step(
            index=self.index,
            time_ns=log_time_ns,
            tactile_ut=np.asarray(frame.flux_ut, dtype=np.float32),
            image=image,
            image_time_ns=image_time,
            pump_on=ctx.pump[0],
            flow_ml_s=ctx.pump[1],
            phase=FILL_PHASE,
            grip_force_n=ctx.grip_force_n,
            phase_since_ns=self.phase_at(log_time_ns)[1],
        )
        self.index += 1
        decision = self.pipeline.step(step)
        self.decisions.append(decision)
        now = rig.clock.now_ns()
        rig.publish(
            T.ESTIMATE,
            now,
            now,
            estimate_message(decision, model_id=self.pipeline.estimator.model_id),
        )
        if self.grasp and decision.plan_change is not None:
            command_gripper(
                rig,
                position_m=0.0,
                speed_m_s=GRIP_SPEED_M_S,
                force_n=decision.plan_change.force_n,
                source=GRASP_SOURCE,
                plan=decision.plan_change.name,
            )
        if decision.pump_command is False:
            set_pump(rig, on=False, source=PUMP_SOURCE)
            self.stop_command_ns = rig.clock.now_ns()
            return True
        return False

    @property
    def stop_estimate_ml(self) -> float | None:
        return None if self.pipeline.pump is None else self.pipeline.pump.stopped_at_ml

    @property
    def stop_step_ns(self) -> int | None:
        """Log time of the tactile frame whose estimate stopped the pump."""
        return None if self.pipeline.pump is None else self.pipeline.pump.stop_time_ns


@dataclass(frozen=True, slots=True)
class CarryMove:
    """The manipulation move after a fill: carry the cup ``distance_m`` sideways while raising
    it ``raise_m``, dwell, and bring it back (a pick-and-place: the vertical accelerations load
    the grasp beyond the cup's weight)."""

    distance_m: float = 0.25
    raise_m: float = 0.10
    leg_s: float = 2.0
    """Time given to each leg (the arm's own speed and acceleration limits shape the motion)."""
    dwell_s: float = 0.5


def carry(move: CarryMove) -> Manipulation:
    """The protocol's manipulation hook for :class:`CarryMove`."""

    def manipulation(rig: Rig, wait: Callable[[float], None]) -> None:
        if rig.arm is None:
            raise ConfigError("the grasp-adjustment evaluation needs a rig with an arm")
        now = rig.clock.now_ns()
        text = f"manipulation: carry {move.distance_m:g} m, {move.raise_m:g} m up, and back"
        rig.publish(
            T.EVENTS,
            now,
            now,
            TrialEvent(event_time_ns=now, kind=TrialEvent.ANNOTATION, text=text),
        )
        rig.arm.move(dy_m=move.distance_m, dz_m=move.raise_m)
        wait(move.leg_s)
        wait(move.dwell_s)
        rig.arm.move(dy_m=-move.distance_m, dz_m=-move.raise_m)
        wait(move.leg_s)

    return manipulation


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
    """Why a trial that did not complete ended (the device or write error, the interrupt)."""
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
            "reason": self.reason,
        }


def _event_counts(path: Path, *, since_ns: int | None) -> tuple[int, int]:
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


def _log_ground_truth(path: Path, stop_ns: int | None) -> tuple[float | None, float | None]:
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


def run_fill(
    rig: Rig,
    estimator: Estimator,
    spec: TrialSpec,
    path: Path,
    *,
    plans_for: Callable[[Mapping[str, Any]], GraspPlans],
    filter_config: FilterConfig | None,
    grasp_controller: bool,
    move: CarryMove | None = None,
    recording: RecordingConfig | None = None,
    stop_rule: str = "estimate",
) -> FillRun:
    """Record one closed-loop fill of ``spec`` (scenario ``fill``) into ``path``.

    ``plans_for(trial_info)``: the grasp plans for this trial (from the rig config and the
    trial's nominal grip force). ``move``: append the manipulation move after the fill.
    ``stop_rule``: the pump law's ``estimate`` or ``interval`` rule.
    """
    assert spec.target_ml is not None
    loop: ClosedLoop | None = None

    def protocol(rig_: Rig, spec_: TrialSpec, **kwargs: Any) -> ProtocolResult:
        nonlocal loop
        pipeline = Pipeline(
            estimator,
            target_ml=spec_.target_ml,
            plans=plans_for(kwargs.get("trial_info") or {}),
            filter_config=filter_config,
            stop_rule=stop_rule,
        )
        loop = ClosedLoop(pipeline, grasp=grasp_controller)
        kwargs["fill_controller"] = loop
        if move is not None:
            kwargs["manipulation"] = carry(move)
        rig_.subscribe(loop.sink)
        try:
            return run_trial(rig_, spec_, **kwargs)
        finally:
            rig_.unsubscribe(loop.sink)

    result: TrialResult = record_trial(rig, spec, path, config=recording, protocol=protocol)
    fill_start = next(
        (t for name, t in (result.protocol.phases if result.protocol else []) if name == "fill"),
        None,
    )
    slips, deformations = _event_counts(result.path, since_ns=fill_start)
    assert loop is not None
    changes = [p.name for _, p in loop.pipeline.grasp.changes] if grasp_controller else []
    pump = loop.pipeline.pump
    at_stop, last_truth = _log_ground_truth(result.path, loop.stop_step_ns)
    final, source = result.outcome.final_measured_volume_ml, "rig"
    if final is None or not math.isfinite(final):
        final, source = (last_truth, "log") if last_truth is not None else (None, "")
    return FillRun(
        path=result.path,
        status=result.status,
        target_ml=spec.target_ml,
        stop_estimate_ml=loop.stop_estimate_ml,
        final_ml=final,
        slips=slips,
        deformations=deformations,
        fill_stop=result.protocol.fill_stop if result.protocol else "",
        grasp_controller=grasp_controller,
        filtered=filter_config is not None,
        flow_ml_s=spec.flow_ml_s,
        plan_changes=changes,
        reason="" if result.ok else (str(result.error) if result.error else result.outcome.reason),
        final_source=source,
        stop_ground_truth_ml=at_stop,
        stop_low_ml=None if pump is None else pump.stopped_at_low_ml,
        stop_high_ml=None if pump is None else pump.stopped_at_high_ml,
        stop_rule=stop_rule,
        baseline_frames=loop.pipeline.baseline.frames,
        camera=bool(getattr(rig, "camera_enabled", True)),
    )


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
    runs the controller stopped), how often the ground truth lay in the interval at the stop,
    slips, deformations and the grasp success rate."""
    errors = [r.error_ml for r in runs if r.error_ml is not None]
    overshoot = [r.overshoot_ml for r in runs if r.overshoot_ml is not None]
    at_stop = [r.estimate_error_at_stop_ml for r in runs]
    inside = [r.truth_in_interval_at_stop for r in runs if r.truth_in_interval_at_stop is not None]
    ok = [r.grasp_ok for r in runs]
    return {
        "runs": len(runs),
        "complete": sum(r.status == "complete" for r in runs),
        "error_ml": _stats(errors),
        "overshoot_ml": _stats(overshoot),
        "estimate_error_at_stop_ml": _stats([v for v in at_stop if v is not None]),
        "truth_in_interval_at_stop": (sum(inside) / len(inside)) if inside else None,
        "slips": sum(r.slips for r in runs),
        "deformations": sum(r.deformations for r in runs),
        "runs_with_slip": sum(r.slips > 0 for r in runs),
        "runs_with_deformation": sum(r.deformations > 0 for r in runs),
        "grasp_success_rate": (sum(ok) / len(ok)) if ok else math.nan,
        "stopped_by": {
            k: sum(r.fill_stop == k for r in runs) for k in sorted({r.fill_stop for r in runs})
        },
    }


def run_fill_batch(
    *,
    rig: Rig,
    estimator: Estimator,
    out: Path,
    target_ml: float,
    runs: int,
    seed: int,
    flow_ml_s: float | None = None,
    start_ml: float = 0.0,
    hold_s: float = 2.0,
    filter_config: FilterConfig | None = None,
    grasp: bool = True,
    manipulation: bool = False,
    grasp_eval: bool = False,
    grip_force_n: float | None = None,
    grasp_table: Mapping[str, Any] | None = None,
    recording: RecordingConfig | None = None,
    report: Callable[[str], None] | None = None,
    stop_rule: str = "estimate",
) -> dict[str, Any]:
    """``runs`` closed-loop fills of a connected ``rig`` into ``out/fill_NNNN[_variant].mcap``.

    Run ``i`` uses the seed :func:`recorder.batch.trial_seed` ``(seed, i)``, so its world (start
    perturbations, flow error, friction) is the same in every variant. ``grasp_eval``: each run
    twice, with and without the grasp controller, both with the carry move. ``grip_force_n``:
    the nominal grip force of every trial (default: the rig's). ``grasp_table``: the rig
    config's ``[grasp]`` table (default: the plans around the nominal force). ``stop_rule``:
    ``estimate`` (eq. 4.1) or ``interval`` (the interval's lower end reaches the target; needs
    a checkpoint with an interval). Returns the summary (``variants`` maps a variant name to
    :func:`summarise` of its runs; ``runs_detail`` lists every run).
    """
    from recorder.batch import trial_seed

    if stop_rule == "interval" and estimator.interval_ml is None:
        raise ConfigError(
            f"--stop-rule interval needs a checkpoint with an interval; {estimator.model_id} "
            "has none (interval_ml; vt-train records one from its cross-validation folds)"
        )
    out.mkdir(parents=True, exist_ok=True)
    if grasp_eval:
        variants = {"grasp controller": True, "no grasp controller": False}
        move: CarryMove | None = CarryMove()
    else:
        variants = {"grasp controller" if grasp else "no grasp controller": grasp}
        move = CarryMove() if manipulation else None
    if move is not None and rig.arm is None:
        raise ConfigError(
            "--manipulation / --grasp-eval need a rig with an arm (add [arm] to the rig config)"
        )
    max_force = rig.gripper.max_force_n

    def plans_for(info: Mapping[str, Any]) -> GraspPlans:
        nominal = info.get("grip_force_n", grip_force_n)
        config = {"grasp": grasp_table} if grasp_table else dict(info.get("rig_config") or {})
        return grasp_plans_from_config(
            config,
            nominal_force_n=None if nominal is None else float(nominal),
            max_force_n=max_force,
        )

    results: dict[str, list[FillRun]] = {name: [] for name in variants}
    stopped: FillRun | None = None
    for i in range(runs):
        if stopped is not None:
            break
        for name, with_grasp in variants.items():
            suffix = "" if len(variants) == 1 else ("_grasp" if with_grasp else "_nograsp")
            spec = TrialSpec(
                trial_id=f"fill_{i:04d}{suffix}",
                scenario="fill",
                volume_ml=start_ml,
                target_ml=target_ml,
                flow_ml_s=flow_ml_s,
                hold_s=hold_s,
                grip_force_n=grip_force_n,
                seed=trial_seed(seed, i),
                batch_index=i,
            )
            run = run_fill(
                rig,
                estimator,
                spec,
                out / f"{spec.trial_id}.mcap",
                plans_for=plans_for,
                filter_config=filter_config,
                grasp_controller=with_grasp,
                move=move,
                recording=recording,
                stop_rule=stop_rule,
            )
            results[name].append(run)
            if report is not None:
                report(_run_line(spec.trial_id, run))
            if run.status != "complete":
                # As vt-record: a trial that did not complete ends the batch (interrupt,
                # device failure, full disk); its log is kept.
                stopped = run
                break
    summaries = {name: summarise(rs) for name, rs in results.items()}
    first = next(iter(summaries.values()))
    return {
        "model_id": estimator.model_id,
        "target_ml": target_ml,
        "flow_ml_s": flow_ml_s,
        "start_ml": start_ml,
        "filter": filter_config is not None,
        "stop_rule": stop_rule,
        "interval_ml": estimator.interval_ml,
        "interval_level": estimator.interval_level,
        "tactile_input": estimator.info.tactile_input if estimator.uses_tactile else None,
        "camera": bool(getattr(rig, "camera_enabled", True)),
        "manipulation": move is not None,
        "grip_force_n": grip_force_n,
        "runs": runs,
        "stopped": None
        if stopped is None
        else {"log": str(stopped.path), "status": stopped.status, "reason": stopped.reason},
        "error_ml": first["error_ml"],
        "estimate_error_at_stop_ml": first["estimate_error_at_stop_ml"],
        "variants": summaries,
        "runs_detail": [r.to_dict() for rs in results.values() for r in rs],
    }


def _run_line(trial_id: str, run: FillRun) -> str:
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
        f"deformation {run.deformations}"
    )
