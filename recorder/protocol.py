"""The trial protocol: approach, close, lift, hold or fill, release, done.

:func:`run_trial` drives one trial on any :class:`~rigs.rig.Rig` as a straight sequence of
phases (a state machine with one path; an early end leaves it from any state). Entering a phase
publishes a ``TrialEvent`` of kind ``PHASE`` on :data:`schemas.topics.EVENTS`; every gripper
command is published on :data:`schemas.topics.GRIPPER_COMMAND` with its source before it is
sent; pump commands carry their source to the pump, which publishes its state.

The approach (gripper open, before the close command) lasts ``ProtocolConfig.approach_s`` and
at least until ``ProtocolConfig.baseline_frames`` tactile frames (:data:`schemas.tactile.
MIN_BASELINE_FRAMES`) have been published, on any rig: they are the skin's pre-contact baseline
(:func:`schemas.tactile.pre_contact_baseline`), all logged before the close command in log
time. A skin that does not deliver them within ``baseline_timeout_s`` fails the trial with a
:class:`DeviceError` before the gripper closes.

Static trials hold the cup for ``spec.hold_s``. Fill trials run the pump while holding:

- open loop (no controller): the pump runs until the integral of its commanded flow reaches
  ``spec.target_ml - start volume``; the last wait is cut to the remaining time, so the commanded
  volume is exact to the clock's resolution;
- closed loop: ``fill_controller(rig, log_time_ns, frame)`` is called on every tactile frame,
  on the thread that runs the protocol, as soon as the frame is published (so a command it sends
  reaches the pump within one tactile period); it returns True when the fill is done. The pump is
  switched off when it says so. A safety limit on the commanded volume
  (:func:`fill_safety_limit_ml`) and a time limit stop a controller that never does.

Then the cup is held for ``spec.hold_s`` (settling), lowered and released.

Time passes only through ``rig.wait`` / ``rig.wait_for``, in steps of at most
``ProtocolConfig.step_s``; before each step the :class:`StopSignal` is checked, so Ctrl-C or a
writer failure ends the trial within one step (:class:`TrialStopped`). On any early end the pump
is switched off and nothing else moves: the operator takes over a rig that stopped mid-trial.
"""

from __future__ import annotations

import contextlib
import inspect
import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, cast

from recorder.pour import FillStopped as FillStopped
from recorder.pour import PumpIntegral, check_fill_target, fill_bound_ml, fill_safety_limit_ml
from rigs.rig import LIFT_HEIGHT_M, Rig, TrialSpec
from schemas.errors import ConfigError, DeviceError, VtError
from schemas.messages import GripperCommand, TactileFrame, TrialEvent
from schemas.metadata import MAX_VOLUME_ML
from schemas.tactile import BASELINE_PHASE, MIN_BASELINE_FRAMES
from schemas.topics import EVENTS, GRIPPER_COMMAND, GRIPPER_STATE, TACTILE

FillController = Callable[[Rig, int, TactileFrame], bool]
"""``(rig, log_time_ns, frame) -> done``: called on every tactile frame of the fill phase."""

Manipulation = Callable[[Rig, Callable[[float], None]], None]
"""``(rig, wait)``: a move made while the cup is held after the fill or static hold (e.g. carry
the cup); ``wait(seconds)`` lets rig time pass with the stop signal checked."""

PROTOCOL_SOURCE = "protocol"


class TrialStopped(VtError):
    """The trial was asked to end early (Ctrl-C, a failed writer); the message says why."""


class StopSignal:
    """Asks a running trial to end at its next step. Thread-safe; the first request wins.

    ``status`` is what the trial's outcome will say (``interrupted`` for Ctrl-C, ``incomplete``
    for a failure), ``reason`` why.
    """

    def __init__(self) -> None:
        self._event = threading.Event()
        self._lock = threading.Lock()
        self.status = "interrupted"
        self.reason = ""

    def request(self, status: str, reason: str) -> bool:
        """Ask the trial to stop; returns False when a stop was already requested."""
        with self._lock:
            if self._event.is_set():
                return False
            self.status = status
            self.reason = reason
            self._event.set()
            return True

    def is_set(self) -> bool:
        return self._event.is_set()

    def check(self) -> None:
        """Raise :class:`TrialStopped` if a stop was requested."""
        if self._event.is_set():
            raise TrialStopped(self.reason or self.status)


@dataclass(frozen=True, slots=True)
class ProtocolConfig:
    """Timings and set points of the protocol (seconds of rig time, SI units)."""

    approach_s: float = 0.5
    """Gripper open, moving onto the cup (the shortest approach; see ``baseline_frames``)."""
    baseline_frames: int = MIN_BASELINE_FRAMES
    """Tactile frames the approach phase guarantees (gripper open, before the close command):
    the skin's pre-contact baseline (:func:`schemas.tactile.pre_contact_baseline`). The approach
    lasts ``approach_s`` or until this many frames have been published, whichever is longer,
    and the close command comes after the last of them in log time; 0 turns the wait off."""
    baseline_timeout_s: float = 3.0
    """Fewer than ``baseline_frames`` tactile frames this long (rig time, s) after the approach
    began: the trial fails with a DeviceError (the skin sends nothing, or too slowly)."""
    close_speed_m_s: float = 0.05
    close_timeout_s: float = 3.0
    """No object detected this long after the close command: the trial fails (DeviceError)."""
    settle_s: float = 0.3
    """Pause after contact, before lifting."""
    lift_height_m: float = LIFT_HEIGHT_M
    lift_s: float = 0.7
    """Time given to the lift motion before the hold starts."""
    grip_force_n: float = 20.0
    """Commanded grip force when neither the spec nor the rig's trial info sets one."""
    fill_flow_ml_s: float = 5.0
    """Pump flow of fill trials when the spec sets none."""
    fill_timeout_factor: float = 2.0
    """Closed loop: stop after this many times the open-loop fill time (plus 5 s)."""
    lower_s: float = 0.7
    """Time given to lowering the cup back onto the table before the gripper opens."""
    release_s: float = 0.5
    """Gripper opening, before ``done``."""
    step_s: float = 0.1
    """Longest single wait: the stop signal is checked at least this often (rig time)."""
    tactile_timeout_s: float = 0.5
    """Closed loop: no tactile frame for this long (5 periods at 10 Hz) during the fill is a
    silent sensor: the pump stops (``fill_stop`` ``"safety"``)."""


@dataclass(slots=True)
class ProtocolResult:
    """What the protocol did: phases entered (name, log time ns), the commanded pump volume."""

    phases: list[tuple[str, int]] = field(default_factory=list)
    start_volume_ml: float | None = None
    pumped_ml: float = 0.0
    """Integral of the commanded flow while the pump ran, ml."""
    fill_stop: str = ""
    """How the fill ended: "open_loop", "controller", "safety", "volume_limit", "time_limit"
    ("" static)."""
    fill_stop_reason: str = ""
    """Why a fill stopped early ("safety" or a limit), in words; "" otherwise."""
    grip_force_n: float = 0.0

    def phase_start_ns(self, phase: str) -> int | None:
        """Log time (ns) at which ``phase`` was first entered; None if the trial never was."""
        return next((t for name, t in self.phases if name == phase), None)

    def phase_starts_s(self, origin_ns: int) -> dict[str, float]:
        """Each entered phase's start in seconds of log time after ``origin_ns`` (e.g. the
        trial's ``start_time_ns``), in the order entered (each phase is entered once)."""
        return {name: (t - origin_ns) * 1e-9 for name, t in self.phases}


def run_trial(
    rig: Rig,
    spec: TrialSpec,
    *,
    trial_info: Mapping[str, Any] | None = None,
    fill_controller: FillController | None = None,
    stop: StopSignal | None = None,
    config: ProtocolConfig | None = None,
    max_volume_ml: float = MAX_VOLUME_ML,
    manipulation: Manipulation | None = None,
) -> ProtocolResult:
    """Run the protocol for one trial that ``rig.begin_trial(spec)`` has prepared.

    ``manipulation``: called at the start of the ``hold`` phase (which it forces, even with
    ``spec.hold_s`` 0), before the hold's wait.

    ``trial_info``: what ``begin_trial`` returned (the start volume and perturbed grip force are
    read from it). ``max_volume_ml``: the largest fill target, which sets the fill safety limit
    (:func:`fill_safety_limit_ml`). Raises :class:`TrialStopped` when
    ``stop`` is set, :class:`DeviceError` when a device fails or the grasp finds no object,
    :class:`ConfigError` for a fill trial on a rig without a pump or with an unreachable target.
    """
    cfg = config or ProtocolConfig()
    stop = stop or StopSignal()
    info = trial_info or {}
    result = ProtocolResult(start_volume_ml=start_volume(spec, info))
    result.grip_force_n = _grip_force(rig, spec, info, cfg)
    if spec.scenario == "fill":
        _validate_fill(rig, spec, result.start_volume_ml, max_volume_ml)
    pump_started = False
    try:
        _enter(rig, result, BASELINE_PHASE)
        _open_gripper(rig, cfg)
        _approach(rig, stop, cfg)

        _enter(rig, result, "close")
        command_gripper(
            rig,
            position_m=0.0,
            speed_m_s=cfg.close_speed_m_s,
            force_n=result.grip_force_n,
            source=PROTOCOL_SOURCE,
        )
        _await_contact(rig, stop, cfg)
        _wait(rig, cfg.settle_s, stop, cfg)

        _enter(rig, result, "lift")
        if rig.arm is not None:
            rig.arm.lift(cfg.lift_height_m)
        _wait(rig, cfg.lift_s, stop, cfg)

        if spec.scenario == "fill":
            _enter(rig, result, "fill")
            pump_started = True
            _fill(rig, spec, result, fill_controller, stop, cfg, max_volume_ml)
        if spec.scenario != "fill" or spec.hold_s > 0 or manipulation is not None:
            _enter(rig, result, "hold")
            if manipulation is not None:
                manipulation(rig, lambda seconds: _wait(rig, seconds, stop, cfg))
            _wait(rig, spec.hold_s, stop, cfg)

        _enter(rig, result, "release")
        if rig.arm is not None:
            rig.arm.lower()
            _wait(rig, cfg.lower_s, stop, cfg)
        _open_gripper(rig, cfg)
        _wait(rig, cfg.release_s, stop, cfg)
        _enter(rig, result, "done")
    except BaseException:
        if pump_started:
            _pump_off_quietly(rig)
        raise
    return result


# -- commands (also used by the closed-loop controllers) ---------------------------------------


def command_gripper(
    rig: Rig,
    *,
    position_m: float,
    speed_m_s: float,
    force_n: float,
    source: str,
    plan: str = "",
) -> None:
    """Publish a ``GripperCommand`` (log time now) on GRIPPER_COMMAND, then send it."""
    _publish_command(rig, position_m, speed_m_s, force_n, source, plan)
    rig.gripper.command(position_m=position_m, speed_m_s=speed_m_s, force_n=force_n)


def _publish_command(
    rig: Rig, position_m: float, speed_m_s: float, force_n: float, source: str, plan: str
) -> None:
    now = rig.clock.now_ns()
    msg = GripperCommand(
        command_time_ns=now,
        position_m=position_m,
        speed_m_s=speed_m_s,
        force_n=force_n,
        source=source,
        plan=plan,
    )
    rig.publish(GRIPPER_COMMAND, now, now, msg)


def set_pump(rig: Rig, *, on: bool, flow_ml_s: float | None = None, source: str) -> None:
    """Switch the rig's pump, telling it who asked (``source``) when its ``set`` takes the
    keyword (the pump then publishes its state with that source)."""
    pump = rig.pump
    if pump is None:
        raise ConfigError("this rig has no pump (add one to the rig config for fill trials)")
    if _takes_source(pump.set):
        cast(Any, pump).set(on=on, flow_ml_s=flow_ml_s, source=source)
    else:
        pump.set(on=on, flow_ml_s=flow_ml_s)


def _takes_source(method: Callable[..., Any]) -> bool:
    try:
        params = inspect.signature(method).parameters
    except (TypeError, ValueError):
        return False
    return "source" in params or any(p.kind is p.VAR_KEYWORD for p in params.values())


# -- phases ------------------------------------------------------------------------------------


def _enter(rig: Rig, result: ProtocolResult, phase: str) -> None:
    now = rig.clock.now_ns()
    rig.publish(EVENTS, now, now, TrialEvent(event_time_ns=now, kind=TrialEvent.PHASE, phase=phase))
    result.phases.append((phase, now))


def _open_gripper(rig: Rig, cfg: ProtocolConfig) -> None:
    # The open command has no set point of its own (each gripper opens fully); it is logged as a
    # command with the gripper's largest opening where the gripper states it, else NaN.
    opening = float(getattr(rig.gripper, "max_opening_m", math.nan))
    _publish_command(rig, opening, cfg.close_speed_m_s, 0.0, PROTOCOL_SOURCE, "open")
    rig.gripper.open()


def _approach(rig: Rig, stop: StopSignal, cfg: ProtocolConfig) -> None:
    """Hold the gripper open for ``approach_s`` and until ``baseline_frames`` tactile frames
    have arrived (counted as ``wait_for`` returns them), then let the clock pass the last one,
    so that every one of them lies before the close command in log time."""
    start_ns = rig.clock.now_ns()
    deadline_ns = start_ns + _ns(cfg.baseline_timeout_s)
    frames, last_ns = 0, start_ns
    while frames < cfg.baseline_frames:
        stop.check()
        remaining_s = (deadline_ns - rig.clock.now_ns()) / 1e9
        if remaining_s <= 0:
            raise DeviceError(
                f"tactile sensor: {frames} of {cfg.baseline_frames} frames within "
                f"{cfg.baseline_timeout_s:g} s of opening the gripper, too few for the skin's "
                f"pre-contact baseline (is it streaming?)"
            )
        got = rig.wait_for(TACTILE, timeout_s=min(remaining_s, cfg.step_s))
        if got is not None:
            frames += 1
            last_ns = max(last_ns, got[0])
    _wait(rig, (start_ns + _ns(cfg.approach_s) - rig.clock.now_ns()) / 1e9, stop, cfg)
    if frames and rig.clock.now_ns() <= last_ns:
        _wait(rig, 1e-3, stop, cfg)


def _await_contact(rig: Rig, stop: StopSignal, cfg: ProtocolConfig) -> None:
    deadline = rig.clock.now_ns() + _ns(cfg.close_timeout_s)
    while True:
        stop.check()
        latest = rig.latest(GRIPPER_STATE)
        if latest is not None and latest[1].object_detected:
            return
        remaining_s = (deadline - rig.clock.now_ns()) / 1e9
        if remaining_s <= 0:
            raise DeviceError(
                f"gripper: no object detected within {cfg.close_timeout_s:g} s of closing"
            )
        rig.wait_for(GRIPPER_STATE, timeout_s=min(remaining_s, cfg.step_s))


def _fill(
    rig: Rig,
    spec: TrialSpec,
    result: ProtocolResult,
    controller: FillController | None,
    stop: StopSignal,
    cfg: ProtocolConfig,
    max_volume_ml: float,
) -> None:
    flow = spec.flow_ml_s if spec.flow_ml_s is not None else cfg.fill_flow_ml_s
    start = result.start_volume_ml or 0.0
    assert spec.target_ml is not None  # checked by _validate_fill
    wanted_ml = spec.target_ml - start
    assert rig.pump is not None  # checked by _validate_fill
    tolerance = rig.pump.calibration_tolerance_frac
    limit_ml = min(
        fill_safety_limit_ml(max_volume_ml, tolerance) - start,
        fill_bound_ml(spec.target_ml, start, tolerance),
    )
    set_pump(rig, on=True, flow_ml_s=flow, source=PROTOCOL_SOURCE)
    pumped = PumpIntegral(rig, flow)
    try:
        if controller is None:
            while pumped.ml < wanted_ml - 1e-9:
                stop.check()
                remaining_s = (wanted_ml - pumped.ml) / max(pumped.flow_ml_s, 1e-9)
                rig.wait(min(remaining_s, cfg.step_s))
                pumped.update()
            result.fill_stop = "open_loop"
        else:
            result.fill_stop, result.fill_stop_reason = _closed_loop(
                rig, controller, pumped, stop, cfg, wanted_ml, limit_ml
            )
    finally:
        set_pump(rig, on=False, source=PROTOCOL_SOURCE)
        pumped.update()
        result.pumped_ml = pumped.ml


def _closed_loop(
    rig: Rig,
    controller: FillController,
    pumped: PumpIntegral,
    stop: StopSignal,
    cfg: ProtocolConfig,
    wanted_ml: float,
    limit_ml: float,
) -> tuple[str, str]:
    """Run the controller on every tactile frame until it, a safety stop or a limit ends the
    fill; returns ``(fill_stop, reason)`` (the pump is switched off by the caller)."""
    open_loop_s = wanted_ml / max(pumped.flow_ml_s, 1e-9)
    deadline = rig.clock.now_ns() + _ns(cfg.fill_timeout_factor * open_loop_s + 5.0)
    while True:
        stop.check()
        sample = rig.wait_for(TACTILE, timeout_s=cfg.tactile_timeout_s)
        pumped.update()
        try:
            if sample is None:
                raise FillStopped(
                    f"tactile sensor silent: no frame for {cfg.tactile_timeout_s:g} s during "
                    "the fill",
                    fault=True,
                )
            log_time_ns, frame = sample
            if controller(rig, log_time_ns, frame):
                return "controller", ""
        except FillStopped as exc:
            set_pump(rig, on=False, source=PROTOCOL_SOURCE)
            pumped.update()
            reason = f"{exc.reason} ({pumped.ml:.1f} ml pumped)"
            kind = TrialEvent.FAULT if exc.fault else TrialEvent.ANNOTATION
            _annotate(rig, f"pump stopped: {reason}", kind=kind)
            return "safety", reason
        pumped.update()
        if pumped.ml >= limit_ml:
            reason = (
                f"the pump delivered its bound ({pumped.ml:.1f} ml pumped, the target's "
                f"{wanted_ml:.1f} ml plus the pump's tolerance) before the estimate reached the "
                "target"
            )
            _annotate(rig, f"fill stopped: {reason}")
            return "volume_limit", reason
        if rig.clock.now_ns() >= deadline:
            _annotate(rig, "fill stopped at the time limit")
            return "time_limit", "the fill ran past its time limit"


def _annotate(rig: Rig, text: str, *, kind: TrialEvent.Kind = TrialEvent.ANNOTATION) -> None:
    now = rig.clock.now_ns()
    rig.publish(EVENTS, now, now, TrialEvent(event_time_ns=now, kind=kind, text=text))


def _wait(rig: Rig, seconds: float, stop: StopSignal, cfg: ProtocolConfig) -> None:
    """Let ``seconds`` of rig time pass in steps of at most ``cfg.step_s``."""
    end_ns = rig.clock.now_ns() + _ns(seconds)
    while True:
        stop.check()
        remaining_s = (end_ns - rig.clock.now_ns()) / 1e9
        if remaining_s <= 1e-6:
            return
        rig.wait(min(remaining_s, cfg.step_s))


def _pump_off_quietly(rig: Rig) -> None:
    # The error that ended the trial is the one the operator needs to see.
    with contextlib.suppress(Exception):
        set_pump(rig, on=False, source=PROTOCOL_SOURCE)


# -- set points --------------------------------------------------------------------------------


def start_volume(spec: TrialSpec, info: Mapping[str, Any]) -> float | None:
    """The volume in the cup when the trial starts: the rig's premeasured one (its trial info),
    else the spec's; None when neither says."""
    value = info.get("premeasured_volume_ml", spec.volume_ml)
    return None if value is None else float(value)


def _grip_force(rig: Rig, spec: TrialSpec, info: Mapping[str, Any], cfg: ProtocolConfig) -> float:
    if spec.grip_force_n is not None:
        force = spec.grip_force_n
    else:
        force = float(info.get("grip_force_n", cfg.grip_force_n))
    return min(force, rig.gripper.max_force_n)


def _validate_fill(rig: Rig, spec: TrialSpec, start_ml: float | None, max_volume_ml: float) -> None:
    if rig.pump is None:
        raise ConfigError("fill trials need a pump; this rig has none")
    if spec.target_ml is None:
        raise ConfigError("a fill trial needs a target volume (--fill-to-ml ML)")
    check_fill_target(
        spec.target_ml, start_ml=start_ml or 0.0, max_volume_ml=max_volume_ml, what="fill target"
    )
    if spec.flow_ml_s is not None and spec.flow_ml_s <= 0:
        raise ConfigError(f"pump flow must be positive, got {spec.flow_ml_s:g} ml/s")


def _ns(seconds: float) -> int:
    return round(seconds * 1e9)
