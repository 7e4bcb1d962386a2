"""One tactile step through estimator, filter and controllers: the code replay and fill share.

:class:`Pipeline.step` takes a :class:`replay.player.Step` (built from a log by the player, or
from a rig's newest samples by the closed-loop fill) and returns a :class:`Decision`. Replay and
closed loop differ only in where steps come from and where decisions go, so what ``vt-replay``
shows is what ``vt-fill`` does.

Every step feeds the grasp's pre-contact baseline (:class:`replay.baseline.BaselineTracker`: the
frames of the approach). The estimator runs only once the lift has succeeded, while the cup is
held (``hold`` and ``fill``), as in the paper: before that a step's estimate is NaN and costs
nothing. The pump controller acts only during the ``fill`` phase (outside it the protocol owns
the pump); the grasp controller and the filter act while the cup is held (the filter restarts
when a fill begins and takes its first estimate ``FilterConfig.start_after_s`` after the held
phase began; until then the controllers act on the single-step estimate). With the filter on,
both controllers act on the filtered volume; otherwise on the single-step estimate (the paper).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from replay.baseline import BaselineTracker, NoBaselineError
from replay.controllers import GraspController, GraspPlan, GraspPlans, PumpController
from replay.estimator import Estimate, Estimator
from replay.filters import FilterConfig, VolumeKalman
from replay.player import Step
from schemas.tactile import BASELINE_PHASE, GLITCH_JUMP_UT, despike

FILL_PHASE = "fill"
GRIP_SETTLE_S = 1.0
"""After a grasp-plan change the pump controller does not stop the pump for this long: the skin
creeps towards the new grip (2 s time constant in the simulator) and the single-step estimate
swings meanwhile; measured, without it unfiltered fills to 80 and 120 ml stopped at the 50 and
100 ml plan changes (docs/replay.md)."""
HELD_PHASES = ("hold", "fill")


@dataclass(frozen=True, slots=True)
class Decision:
    step: Step
    estimate: Estimate
    """The single-step estimate (NaN volume before the cup is held: the model did not run)."""
    filtered_ml: float
    """The filter's output, NaN when the filter is off or has not started."""
    control_ml: float
    """The volume the controllers acted on."""
    pump_command: bool | None
    """True run / False stop during the fill phase; None outside it (or without a target)."""
    plan_change: GraspPlan | None
    """The new grasp plan when it changed at this step."""
    plan: GraspPlan | None
    """The current grasp plan (None before the cup is held)."""
    control_low_ml: float = math.nan
    """The checkpoint's interval around ``control_ml`` (NaN without one)."""
    control_high_ml: float = math.nan

    @property
    def estimated(self) -> bool:
        """The estimator ran at this step (the cup was held)."""
        return self.step.phase in HELD_PHASES


class Pipeline:
    """Estimator + optional filter + pump and grasp controllers for one trial."""

    def __init__(
        self,
        estimator: Estimator,
        *,
        target_ml: float | None,
        plans: GraspPlans,
        filter_config: FilterConfig | None = None,
        latch: bool = True,
        stop_rule: str = "estimate",
        stop_lead_s: float = 0.0,
        grip_settle_s: float = GRIP_SETTLE_S,
    ) -> None:
        self.estimator = estimator
        self.pump = (
            None
            if target_ml is None
            else PumpController(target_ml, latch=latch, rule=stop_rule, lead_s=stop_lead_s)
        )
        self.grasp = GraspController(plans)
        self.filter_config = filter_config
        self.filter: VolumeKalman | None = None
        self.baseline = BaselineTracker()
        self._last_frame: np.ndarray | None = None
        self._last_raw: np.ndarray | None = None
        self.glitches = 0
        """Tactile frames with a channel's read glitch replaced (see :meth:`_despike`)."""
        self._last_phase: str | None = None
        self._held_since_ns: int | None = None
        self._settle_ns = round(grip_settle_s * 1e9)
        self._plan_changed_ns: int | None = None

    @property
    def target_ml(self) -> float | None:
        return None if self.pump is None else self.pump.target_ml

    @property
    def stop_rule(self) -> str:
        return "estimate" if self.pump is None else self.pump.rule

    def observe(self, step: Step) -> None:
        """What a step tells the pipeline without an estimate: the approach's frames for the
        pre-contact baseline. :meth:`step` calls it; the closed-loop fill calls it for the
        frames the rig publishes before the fill."""
        self.baseline.observe(step)

    def _despike(self, step: Step) -> Step:
        """The step with the skin's read glitches replaced by the previous frame's values
        (:func:`schemas.tactile.despike`); every step feeds the history."""
        frame = np.asarray(step.tactile_ut, dtype=np.float32)
        previous, previous_raw = self._last_frame, self._last_raw
        self._last_raw = frame
        if previous is None or previous_raw is None:
            self._last_frame = frame
            return step
        clean, replaced = despike(previous, frame)
        # a jump that persists from the previous raw frame is a new level, not a glitch: taken
        # one frame late
        kept = replaced & (np.abs(frame - previous_raw) <= GLITCH_JUMP_UT)
        if kept.any():
            clean[kept] = frame[kept]
            replaced &= ~kept
        self._last_frame = clean
        if not replaced.any():
            return step
        self.glitches += 1
        return replace(step, tactile_ut=clean)

    def step(self, step: Step) -> Decision:
        step = self._despike(step)
        self.observe(step)
        held = step.phase in HELD_PHASES
        estimate = self._estimate(step) if held else Estimate(math.nan, None, 0, step.time_ns)
        filtered = self._filter(step, estimate.volume_ml)
        control = filtered if math.isfinite(filtered) else estimate.volume_ml
        low, high = self.estimator.interval(control)
        pump_command = None
        settling = (
            self._plan_changed_ns is not None
            and step.time_ns - self._plan_changed_ns < self._settle_ns
        )
        if self.pump is not None and step.phase == FILL_PHASE:
            if settling and not self.pump.stopped:
                pump_command = True  # the skin is settling to a new grip: no stop on it
            else:
                pump_command = self.pump.step(
                    control, time_ns=step.time_ns, low_ml=low, high_ml=high,
                    flow_ml_s=step.flow_ml_s,
                )
        change = None
        if held and math.isfinite(control):
            change = self.grasp.step(control, time_ns=step.time_ns)
            if change is not None:
                self._plan_changed_ns = step.time_ns
        return Decision(
            step, estimate, filtered, control, pump_command, change, self.grasp.current, low, high
        )

    def _estimate(self, step: Step) -> Estimate:
        est = self.estimator
        nothing = Estimate(math.nan, None, 0, step.time_ns)
        image = step.image if est.uses_image else None
        if est.uses_image and image is None:
            return nothing
        if est.reads_grip_force and not math.isfinite(step.grip_force_n):
            return nothing
        baseline = None
        if est.needs_baseline:
            baseline = self.baseline.baseline_ut()
            if baseline is None:
                raise NoBaselineError(
                    f"{est.model_id} reads the tared tactile input, but this grasp has no "
                    f"tactile frame in the {BASELINE_PHASE} phase before the gripper closed: no "
                    "pre-contact baseline to subtract (use a model on the raw tactile input)"
                )
        return est.estimate(
            image,
            step.tactile_ut if est.uses_tactile else None,
            input_time_ns=step.time_ns,
            baseline_ut=baseline,
            grip_force_n=step.grip_force_n,
        )

    def _filter(self, step: Step, volume_ml: float) -> float:
        """The filtered volume while the cup is held; NaN otherwise, with the filter off, or
        before its start.

        The filter starts afresh when a fill begins, so a replayed fill log and the live fill
        that recorded it (whose hook sees the fill's steps only) filter the same series. Its
        first estimate is the first one ``start_after_s`` after the held phase began: the
        estimates of the cup still settling from the lift do not become its initial state.
        """
        entering_fill = step.phase == FILL_PHASE and self._last_phase != FILL_PHASE
        self._last_phase = step.phase
        if step.phase not in HELD_PHASES:
            self._held_since_ns = None
            return math.nan
        if self._held_since_ns is None or entering_fill:
            self._held_since_ns = step.time_ns
            self.filter = None
        cfg = self.filter_config
        if cfg is None:
            return math.nan
        if self.filter is None:
            if step.time_ns - self._held_since_ns < round(cfg.start_after_s * 1e9):
                return math.nan
            self.filter = VolumeKalman(cfg)
        return self.filter.update(
            volume_ml, time_ns=step.time_ns, pump_on=step.pump_on, flow_ml_s=step.flow_ml_s
        )
