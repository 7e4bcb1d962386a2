"""One tactile step through estimator, filter and controllers: the code replay and fill share.

:class:`Pipeline.step` takes a :class:`replay.player.Step` (built from a log by the player, or
from a rig's newest samples by the closed-loop fill) and returns a :class:`Decision`. Replay and
closed loop differ only in where steps come from and where decisions go, so what ``vt-replay``
shows is what ``vt-fill`` does.

A step goes through three stages: :meth:`Pipeline.prepare` (sequential and cheap: the despiked
frame, the baseline, what the estimator is given, as :class:`StepInputs`),
:meth:`Pipeline.estimate` (the model; an offline replay runs it on many prepared steps at once
with :meth:`Pipeline.estimate_batch`, since there a step's inputs come from the log, never from
an earlier decision) and :meth:`Pipeline.decide` (sequential: the filter and the controllers, in
log order). :meth:`Pipeline.step` chains them for one step, as the closed loop runs it.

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
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import TypeVar

import numpy as np
import torch

from replay.baseline import BaselineTracker, NoBaselineError
from replay.controllers import GraspController, GraspPlan, GraspPlans, PumpController
from replay.estimator import Estimate, Estimator
from replay.filters import FilterConfig, VolumeKalman
from replay.player import Step
from replay.safety import GuardStop, PourGuard
from schemas.tactile import BASELINE_PHASE, GLITCH_JUMP_UT, despike
from training.inference import forward_batch, model_image, volumes_from_outputs

FILL_PHASE = "fill"
GRIP_SETTLE_S = 1.0
"""After a grasp-plan change the estimates are not acted on for this long: the skin creeps
towards the new grip (2 s time constant in the simulator) and the single-step estimate swings
meanwhile (measured: acted on, unfiltered fills to 80 and 120 ml stopped at the 50 and 100 ml
plan changes; docs/replay.md). The controllers act on the volume at the change plus the
commanded flow since (the filter's prediction when the filter runs)."""
HELD_PHASES = ("hold", "fill")
_T = TypeVar("_T")


def _given(value: _T | None) -> _T:
    """An input :meth:`Pipeline.prepare` set for a step the estimator runs at."""
    assert value is not None
    return value


@dataclass(frozen=True, slots=True)
class StepInputs:
    """One step prepared for the estimator (:meth:`Pipeline.prepare`): the step as the
    estimator and controllers see it and, where the estimator runs, exactly what it is given."""

    step: Step
    """The step, its tactile frame's read glitches replaced."""
    runs: bool
    """The estimator runs at this step: the cup is held and every input the model reads has
    been logged (otherwise the step's estimate is NaN and costs nothing)."""
    image: bytes | None = None
    """The newest camera frame's JPEG bytes (None for a model without images)."""
    tactile_ut: np.ndarray | None = None
    """(27,) float32 microtesla (None for a model without tactile input)."""
    baseline_ut: np.ndarray | None = None
    """The grasp's ``(27,)`` pre-contact baseline, microtesla (a model on the tared input)."""
    sensor_stop: GuardStop | None = None
    """A frozen sensor seen at this fill step (:meth:`replay.safety.PourGuard.sensors`)."""
    camera_ok: bool = True
    """False once the camera has frozen (a late-fused model then estimates from touch)."""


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
    guard_stop: GuardStop | None = None
    """Why the pour's guard stopped the pump at this step (:mod:`replay.safety`); the pump
    command is then False."""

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
        stop_confirm: int = 1,
        grip_settle_s: float = GRIP_SETTLE_S,
        guard: PourGuard | None = None,
    ) -> None:
        self.estimator = estimator
        self.guard = guard
        """The pour's safety checks during the fill (None: the pump law alone)."""
        self.delivered_ml = 0.0
        """The commanded flow integrated over the fill's steps while the pump ran, ml."""
        self._delivered_ns: int | None = None
        self.pump = (
            None
            if target_ml is None
            else PumpController(
                target_ml,
                latch=latch,
                rule=stop_rule,
                lead_s=stop_lead_s,
                confirm_steps=stop_confirm,
            )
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
        self._coast_ml: float | None = None
        """The volume the pump controller coasts on while the skin settles (:meth:`_coast`)."""
        self._coast_ns: int | None = None
        self._last_image: list[tuple[bytes, torch.Tensor]] = []

    @property
    def target_ml(self) -> float | None:
        return None if self.pump is None else self.pump.target_ml

    @property
    def stop_rule(self) -> str:
        return "estimate" if self.pump is None else self.pump.rule

    @property
    def stop_lead_s(self) -> float:
        return 0.0 if self.pump is None else self.pump.lead_s

    @property
    def stop_confirm(self) -> int:
        return 1 if self.pump is None else self.pump.confirm_steps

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
        """One step through the three stages, as the closed loop runs them: :meth:`prepare`,
        :meth:`estimate`, :meth:`decide`."""
        inputs = self.prepare(step)
        return self.decide(inputs, self.estimate(inputs))

    def prepare(self, step: Step) -> StepInputs:
        """What the estimator is given at ``step``: the one rule, applied in log order.

        Sequential and cheap (no model call): the tactile frame is despiked, the approach's
        frames feed the baseline, and the estimator runs once the cup is held and every input
        the model reads has been logged. Raises :class:`NoBaselineError` at a held step of a
        tared model whose grasp has no pre-contact baseline.
        """
        sensor_stop = None
        camera_ok = True
        if self.guard is not None and step.phase == FILL_PHASE:
            sensor_stop = self.guard.sensors(step.tactile_ut, step.image)
            camera_ok = not self.guard.camera_frozen
        step = self._despike(step)
        self.observe(step)
        est = self.estimator
        if step.phase not in HELD_PHASES:
            return StepInputs(step, runs=False, sensor_stop=sensor_stop)
        if est.uses_image and step.image is None:
            return StepInputs(step, runs=False, sensor_stop=sensor_stop)
        if est.reads_grip_force and not math.isfinite(step.grip_force_n):
            return StepInputs(step, runs=False, sensor_stop=sensor_stop)
        baseline = None
        if est.needs_baseline:
            baseline = self.baseline.baseline_ut()
            if baseline is None:
                raise NoBaselineError(
                    f"{est.model_id} reads the tared tactile input, but this grasp has no "
                    f"tactile frame in the {BASELINE_PHASE} phase before the gripper closed: no "
                    "pre-contact baseline to subtract (use a model on the raw tactile input)"
                )
        return StepInputs(
            step,
            runs=True,
            image=step.image if est.uses_image else None,
            tactile_ut=step.tactile_ut if est.uses_tactile else None,
            baseline_ut=baseline,
            sensor_stop=sensor_stop,
            camera_ok=camera_ok,
        )

    def estimate(self, inputs: StepInputs) -> Estimate:
        """The single-step estimate of a prepared step (NaN, no model call, where the
        estimator does not run)."""
        step = inputs.step
        if not inputs.runs:
            return Estimate(math.nan, None, 0, step.time_ns)
        return self.estimator.estimate(
            inputs.image,
            inputs.tactile_ut,
            input_time_ns=step.time_ns,
            baseline_ut=inputs.baseline_ut,
            grip_force_n=step.grip_force_n,
            camera_ok=inputs.camera_ok,
        )

    def estimate_batch(self, inputs: Sequence[StepInputs]) -> list[Estimate]:
        """:meth:`estimate` of several prepared steps with one network call (an offline replay,
        where every step's inputs are known ahead): the same inputs, the same evaluation
        preprocessing (:func:`training.preprocess.prepare_image`, as
        :func:`training.inference.predict_batch` applies it) and one
        :func:`training.inference.forward_batch` on the estimator's runtime.

        Each camera frame is decoded and preprocessed once, however many steps it is the newest
        frame of (the last one is kept for the next call), the distinct frames on as many
        threads as the estimator's torch threads (OpenCV releases the GIL). An estimate's
        ``latency_ns`` is the call's wall time shared out over the estimates it made.
        """
        est = self.estimator
        info = est.info
        runs = [i for i in inputs if i.runs]
        if not runs:
            return [self.estimate(i) for i in inputs]
        t0 = time.perf_counter_ns()
        images = self._images([_given(i.image) for i in runs]) if est.uses_image else None
        tactile = None
        if est.uses_tactile:
            tactile = torch.as_tensor(np.stack([_given(i.tactile_ut) for i in runs]))
        baseline = np.stack([_given(i.baseline_ut) for i in runs]) if est.needs_baseline else None
        grip = np.array([i.step.grip_force_n for i in runs]) if est.reads_grip_force else None
        novelty, novel = np.full(len(runs), math.nan), np.zeros(len(runs), bool)
        if est.uses_tactile and tactile is not None:
            novelty, novel = est.novelty_of(tactile.numpy(), baseline, grip)
        weights = est.image_weights(novel, np.asarray([i.camera_ok for i in runs]))
        est.model.eval()
        heads = forward_batch(
            est.model,
            info,
            images,
            tactile,
            baseline_ut=baseline,
            grip_force_n=grip,
            runner=est.runner,
        )
        volumes = (
            volumes_from_outputs(
                heads,
                config=info.config,
                max_volume_ml=info.max_volume_ml,
                bin_width_ml=info.bin_width_ml,
                image_weight=weights,
            )
            .cpu()
            .numpy()
        )
        probs = None
        if info.config.has_cls:
            probs = torch.softmax(heads["logits"].float(), dim=1).cpu().numpy()
        latency = (time.perf_counter_ns() - t0) // len(runs)
        made = iter(range(len(runs)))
        out = []
        for i in inputs:
            if not i.runs:
                out.append(self.estimate(i))
                continue
            k = next(made)
            volume = float(volumes[k])
            low, high = est.interval(volume)
            row = None if probs is None else probs[k]
            out.append(
                Estimate(
                    volume,
                    row,
                    latency,
                    i.step.time_ns,
                    low,
                    high,
                    float(novelty[k]),
                    bool(novel[k]),
                )
            )
        return out

    def _images(self, jpegs: list[bytes]) -> torch.Tensor:
        """The camera frames preprocessed for the model, uint8 ``(N, 3, side, side)``: each
        distinct frame once (:func:`training.inference.model_image`, as
        :func:`training.inference.predict_batch` prepares its frames)."""
        info = self.estimator.info
        done: dict[bytes, torch.Tensor] = dict(self._last_image)
        fresh = list(dict.fromkeys(j for j in jpegs if j not in done))

        def prepare(jpeg: bytes) -> torch.Tensor:
            return model_image(jpeg, info)

        workers = min(len(fresh), torch.get_num_threads())
        if workers > 1:
            with ThreadPoolExecutor(workers) as pool:
                done.update(zip(fresh, pool.map(prepare, fresh), strict=True))
        else:
            done.update((j, prepare(j)) for j in fresh)
        self._last_image = [(jpegs[-1], done[jpegs[-1]])]
        return torch.stack([done[j] for j in jpegs])

    def decide(self, inputs: StepInputs, estimate: Estimate) -> Decision:
        """The filter and the controllers on a prepared step's estimate (sequential: call it
        for every step, in log order)."""
        step = inputs.step
        held = step.phase in HELD_PHASES
        settling = (
            self._plan_changed_ns is not None
            and step.time_ns - self._plan_changed_ns < self._settle_ns
        )
        # while the skin settles to a new grip its estimates are not used: the filter only
        # predicts, and without it the volume coasts on the commanded flow
        filtered = self._filter(step, math.nan if settling else estimate.volume_ml)
        if math.isfinite(filtered):
            control = filtered
        elif settling:  # a plan change set the coasted volume, from a finite one
            control = self._coast(step)
        else:
            control = estimate.volume_ml
        low, high = self.estimator.interval(control)
        pump_command = None
        guard_stop = None
        if step.phase == FILL_PHASE:
            delivered = self._deliver(step)
            if self.guard is not None:
                guard_stop = self.guard.step(
                    sensor_stop=inputs.sensor_stop,
                    estimate_ml=estimate.volume_ml,
                    # while the skin settles to a new grip its estimates are not used, nor judged
                    novel=estimate.novel and not settling,
                    delivered_ml=delivered,
                )
        if self.pump is not None and step.phase == FILL_PHASE:
            if estimate.novel and not self.estimator.late_fused and not self.pump.stopped:
                # an estimate the model does not know its input for is not acted on; a run of
                # them stops the pump through the guard (replay.safety.NOVEL_STEPS)
                pump_command = True
            else:
                pump_command = self.pump.step(
                    control,
                    time_ns=step.time_ns,
                    low_ml=low,
                    high_ml=high,
                    flow_ml_s=step.flow_ml_s,
                )
            if self.guard is not None and self.guard.stopped is not None:
                pump_command = False  # the guard's stop holds for the rest of the fill
        change = None
        if held and math.isfinite(control):
            change = self.grasp.step(control, time_ns=step.time_ns)
            if change is not None:
                self._plan_changed_ns = step.time_ns
                self._coast_ml, self._coast_ns = control, step.time_ns
        return Decision(
            step,
            estimate,
            filtered,
            control,
            pump_command,
            change,
            self.grasp.current,
            low,
            high,
            guard_stop,
        )

    def _deliver(self, step: Step) -> float:
        """:attr:`delivered_ml` after this fill step: the commanded flow of the pump state
        published before it, over the time since the previous fill step (a step's pump state
        holds from the step before)."""
        since = self._delivered_ns
        if since is None:  # the fill's first step: from the fill's phase event on
            since = step.phase_since_ns if step.phase_since_ns is not None else step.time_ns
        if step.pump_on and math.isfinite(step.flow_ml_s):
            self.delivered_ml += max(step.flow_ml_s, 0.0) * max(step.time_ns - since, 0) * 1e-9
        self._delivered_ns = step.time_ns
        return self.delivered_ml

    def _coast(self, step: Step) -> float:
        """The volume at the last plan change plus the commanded flow since, while the pump
        runs: what the pump delivered while the skin settles (its flow is known to its
        calibration, a few percent; the skin's reading is not known to several ml then)."""
        assert self._coast_ml is not None and self._coast_ns is not None
        if step.pump_on and math.isfinite(step.flow_ml_s) and step.flow_ml_s > 0:
            self._coast_ml += step.flow_ml_s * (step.time_ns - self._coast_ns) * 1e-9
        self._coast_ns = step.time_ns
        return self._coast_ml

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
