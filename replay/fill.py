"""Closed-loop fills, recorded as a batch: ``vt-fill``.

Each fill runs the replay pipeline as the protocol's fill hook (:class:`replay.closed_loop.
ClosedLoop`) and is recorded through :func:`recorder.session.record_trial`: an ordinary trial
log, which ``vt-check``, ``vt-label`` and ``vt-replay`` read like any other.

The fills of one call are a batch, run through vt-record's batch machinery
(:mod:`recorder.batch_folder`): a folder ``fill_0000.mcap``, ``fill_0001.mcap``, ... (with
``--grasp-eval`` ``fill_0000_grasp.mcap`` and ``fill_0000_nograsp.mcap``) and ``batch.json``,
which records the batch's settings (:class:`FillSettings`: model id, target, flow, start volume,
hold, seed, filter, controllers, stop rule, rig, camera). Fill ``i`` has the seed
:func:`recorder.batch_folder.trial_seed` ``(seed, i)``, so its world (start perturbations, flow
error, friction) is the same in every variant and on every resume. Its trial id is
``<batch id>-<i:04d>[_grasp|_nograsp]``, the batch id following vt-record's scheme with the kind
``closedloop`` and a digest of the settings (``sim-closedloop-s<seed>-<digest>``; hardware:
``hardware-closedloop-<digest>-<UTC start>``), so that the fills of two batches labelled into
one dataset never share an id. ``--resume`` continues a batch (its fills already recorded are
skipped; a fill cut short stops it until ``vt-recover`` has rebuilt it) and refuses settings that
contradict ``batch.json``; the first Ctrl-C closes the current fill as ``interrupted`` and stops
the batch, a second raises KeyboardInterrupt at once.

The grasp-adjustment evaluation (the paper's +8 % manipulation success) runs fills followed by a
manipulation move (:func:`carry`: after the fill, the arm carries the cup and brings it
back while it is held) with and without the grasp controller; a run succeeds when the cup neither
slipped nor deformed excessively from the start of the fill to the release.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from recorder.batch_folder import (
    BATCH_FILE,
    BatchLock,
    clean_stale,
    run_trials,
    sigint_stops,
    write_settings_file,
)
from recorder.protocol import Manipulation, ProtocolResult, StopSignal, run_trial, start_volume
from recorder.session import RecordingConfig, TrialResult, record_trial
from replay.closed_loop import GRASP_SOURCE as GRASP_SOURCE
from replay.closed_loop import GRIP_SPEED_M_S as GRIP_SPEED_M_S
from replay.closed_loop import PUMP_SOURCE as PUMP_SOURCE
from replay.closed_loop import ClosedLoop as ClosedLoop
from replay.controllers import GraspPlans, grasp_plans_from_config, require_interval
from replay.estimator import Estimator
from replay.fill_batch import FILL_PREFIX, FillSettings, fill_path, fill_spec, plan_fills
from replay.fill_batch import read_fill_settings as read_fill_settings
from replay.fill_results import FillRun as FillRun
from replay.fill_results import StepTimer, event_counts, log_ground_truth, run_line
from replay.fill_results import summarise as summarise
from replay.filters import FilterConfig
from replay.pipeline import Pipeline
from replay.safety import guard_for
from rigs.rig import Rig, TrialSpec
from schemas import topics as T
from schemas.cli import CountProgress
from schemas.errors import ConfigError
from schemas.messages import TrialEvent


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
    stop_lead_s: float = 0.0,
    stop_confirm: int = 1,
    stop: StopSignal | None = None,
) -> FillRun:
    """Record one closed-loop fill of ``spec`` (scenario ``fill``) into ``path``.

    ``plans_for(trial_info)``: the grasp plans for this trial (from the rig config and the
    trial's nominal grip force). ``move``: append the manipulation move after the fill.
    ``stop_rule``: the pump law's ``estimate`` or ``interval`` rule, ``stop_lead_s`` its lead,
    ``stop_confirm`` its confirmation steps (:class:`replay.controllers.PumpController`).
    ``stop``: the batch's
    stop signal (Ctrl-C ends the fill as ``interrupted``).
    """
    assert spec.target_ml is not None
    loop: ClosedLoop | None = None
    timer: StepTimer | None = None

    def protocol(rig_: Rig, spec_: TrialSpec, **kwargs: Any) -> ProtocolResult:
        nonlocal loop, timer
        info = kwargs.get("trial_info") or {}
        assert rig_.pump is not None  # a fill spec runs on a rig with a pump
        guard = guard_for(
            estimator,
            start_ml=start_volume(spec_, info) or 0.0,
            tolerance_frac=rig_.pump.calibration_tolerance_frac,
        )
        pipeline = Pipeline(
            estimator,
            guard=guard,
            target_ml=spec_.target_ml,
            plans=plans_for(info),
            filter_config=filter_config,
            stop_rule=stop_rule,
            stop_lead_s=stop_lead_s,
            stop_confirm=stop_confirm,
        )
        loop = ClosedLoop(pipeline, grasp=grasp_controller)
        timer = StepTimer(loop)  # each step's wall time: the missed tactile periods
        kwargs["fill_controller"] = timer
        if move is not None:
            kwargs["manipulation"] = carry(move)
        rig_.subscribe(loop.sink)
        try:
            return run_trial(rig_, spec_, **kwargs)
        finally:
            rig_.unsubscribe(loop.sink)

    result: TrialResult = record_trial(
        rig, spec, path, config=recording, protocol=protocol, stop=stop
    )
    fill_start = next(
        (t for name, t in (result.protocol.phases if result.protocol else []) if name == "fill"),
        None,
    )
    slips, deformations = event_counts(result.path, since_ns=fill_start)
    assert loop is not None and timer is not None
    changes = [p.name for _, p in loop.pipeline.grasp.changes] if grasp_controller else []
    pump = loop.pipeline.pump
    at_stop, last_truth = log_ground_truth(result.path, loop.stop_step_ns)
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
        reason=(
            (result.protocol.fill_stop_reason if result.protocol else "")
            if result.ok
            else (str(result.error) if result.error else result.outcome.reason)
        ),
        final_source=source,
        stop_ground_truth_ml=at_stop,
        stop_low_ml=None if pump is None else pump.stopped_at_low_ml,
        stop_high_ml=None if pump is None else pump.stopped_at_high_ml,
        stop_rule=stop_rule,
        baseline_frames=loop.pipeline.baseline.frames,
        camera=bool(getattr(rig, "camera_enabled", True)),
    ).timed(timer)


def run_fill_batch(
    *,
    rig: Rig,
    estimator: Estimator,
    out: Path,
    target_ml: float,
    runs: int | None,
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
    stop_lead_s: float = 0.0,
    stop_confirm: int = 1,
    resume: bool = False,
) -> dict[str, Any]:
    """``runs`` closed-loop fills of a connected ``rig`` into the batch folder ``out``
    (``fill_NNNN[_variant].mcap`` and ``batch.json``; see the module docstring).

    ``grasp_eval``: each run twice, with and without the grasp controller, both with the carry
    move. ``grip_force_n``: the nominal grip force of every trial (default: the rig's).
    ``grasp_table``: the rig config's ``[grasp]`` table (default: the plans around the nominal
    force). ``stop_rule``: ``estimate`` (eq. 4.1) or ``interval`` (the interval's lower end
    reaches the target; needs a checkpoint with an interval); ``stop_lead_s``: the law's lead,
    seconds of the commanded flow (0: eq. 4.1); ``stop_confirm``: consecutive "off" steps before
    the pump stops (1: eq. 4.1). ``resume``: continue the batch in
    ``out`` (``runs`` None: the runs it holds); its settings must match these.

    Returns the summary of the fills recorded by this call (``variants`` maps a variant name to
    :func:`summarise` of its runs; ``runs_detail`` lists every run; ``skipped`` counts the fills
    a resumed batch already held; ``stopped`` says which fill ended the batch early, if one did).
    """
    require_interval(stop_rule, model_id=estimator.model_id, interval_ml=estimator.interval_ml)
    given = FillSettings(
        seed=seed,
        model_id=estimator.model_id,
        target_ml=target_ml,
        flow_ml_s=flow_ml_s,
        start_ml=start_ml,
        hold_s=hold_s,
        filter=filter_config is not None,
        grasp=grasp,
        manipulation=manipulation,
        grasp_eval=grasp_eval,
        grip_force_n=grip_force_n,
        stop_rule=stop_rule,
        stop_lead_s=stop_lead_s,
        stop_confirm=stop_confirm,
        rig=rig.kind,
        camera=bool(getattr(rig, "camera_enabled", True)),
    )
    move = CarryMove() if grasp_eval or manipulation else None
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

    with BatchLock(out, command="vt-fill") as lock:
        plan = plan_fills(out, given, runs=runs, resume=resume)
        settings = plan.settings
        results: dict[str, list[FillRun]] = {name: [] for name, _, _ in settings.variants()}
        stop = StopSignal()
        with sigint_stops(stop):
            if lock.create():  # planned again under the lock: another batch may have started
                plan = plan_fills(out, given, runs=runs, resume=resume)
                settings = plan.settings
            clean_stale(out, plan.existing, prefix=FILL_PREFIX)
            if plan.pending:
                write_settings_file(out / BATCH_FILE, settings.to_json())

            progress = CountProgress(len(plan.pending))

            def record(slot: tuple[int, str, bool, str]) -> FillRun:
                index, name, with_grasp, suffix = slot
                spec = fill_spec(settings, index, suffix)
                run = run_fill(
                    rig,
                    estimator,
                    spec,
                    fill_path(out, index, suffix),
                    plans_for=plans_for,
                    filter_config=filter_config,
                    grasp_controller=with_grasp,
                    move=move,
                    recording=recording,
                    stop_rule=stop_rule,
                    stop_lead_s=settings.stop_lead_s,
                    stop_confirm=settings.stop_confirm,
                    stop=stop,
                )
                results[name].append(run)
                if report is not None:
                    progress.finished()
                    report(f"{progress.prefix()} {run_line(spec.trial_id, run)}; {progress.eta()}")
                return run

            batch = run_trials(plan.pending, record, status=lambda r: r.status, stop=stop)
    last = batch.done[-1] if batch.done else None
    stopped: dict[str, Any] | None = None
    if last is not None and (batch.failed is not None or last.status == "interrupted"):
        stopped = {"log": str(last.path), "status": last.status, "reason": last.reason}
    elif batch.interrupted:
        stopped = {"log": None, "status": "interrupted", "reason": "interrupted by Ctrl-C"}
    summaries = {name: summarise(rs) for name, rs in results.items()}
    first = next(iter(summaries.values()))
    return {
        "batch_id": settings.batch_id,
        "model_id": estimator.model_id,
        "target_ml": settings.target_ml,
        "flow_ml_s": settings.flow_ml_s,
        "start_ml": settings.start_ml,
        "filter": settings.filter,
        "stop_rule": settings.stop_rule,
        "stop_lead_s": settings.stop_lead_s,
        "stop_confirm": settings.stop_confirm,
        "interval_ml": estimator.interval_ml,
        "interval_level": estimator.interval_level,
        "tactile_input": estimator.info.tactile_input if estimator.uses_tactile else None,
        "camera": settings.camera,
        "manipulation": move is not None,
        "grip_force_n": settings.grip_force_n,
        "runs": plan.runs,
        **estimator.describe(),
        "missed_periods": sum(r.missed_periods for rs in results.values() for r in rs),
        "skipped": len(plan.existing),
        "stopped": stopped,
        "error_ml": first["error_ml"],
        "estimate_error_at_stop_ml": first["estimate_error_at_stop_ml"],
        "variants": summaries,
        "runs_detail": [r.to_dict() for rs in results.values() for r in rs],
    }
