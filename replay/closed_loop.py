"""The closed loop of a fill: the replay pipeline as the protocol's fill hook.

:class:`ClosedLoop` is the protocol's fill hook (:data:`recorder.protocol.FillController`): the
protocol calls it on every tactile frame of the fill phase, on its own thread, as soon as the
frame is published. It builds the same :class:`replay.player.Step` the player builds from a log
(the frame, the newest camera frame, pump state and measured grip force published before it),
runs the same :class:`replay.pipeline.Pipeline`, publishes the estimate on ``/estimate/volume``,
switches the pump off through ``set_pump(..., source="pump_controller")`` when eq. 4.1 says so,
and sends a grasp plan change as a ``GripperCommand`` with source ``grasp_controller`` and the
plan's name. The command leaves within the call that received the frame, so it reaches the pump
before the next tactile frame (one period, 100 ms at 10 Hz) whenever the estimator's latency is
below that. Before the fill, the loop also listens to what the rig publishes
(:meth:`ClosedLoop.sink`, a subscribed sink): the tactile frames of the approach, in the phase
their log time falls in, go to :meth:`Pipeline.observe`, which collects the grasp's pre-contact
baseline from them as a replay of the log would.
"""

from __future__ import annotations

import bisect
import math
import threading
from dataclasses import dataclass

import numpy as np
from google.protobuf.message import Message

from recorder.protocol import FillStopped, command_gripper, set_pump
from replay.pipeline import FILL_PHASE, Decision, Pipeline
from replay.player import Step
from replay.replayer import estimate_message
from rigs.rig import Rig
from schemas import topics as T
from schemas.grip import GripWindow
from schemas.messages import CompressedImage, GripperState, PumpState, TactileFrame, TrialEvent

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
        self._grip = GripWindow(pipeline.estimator.grip_window_s)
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
                self._grip.add(log_time_ns, float(message.force_n))
            return
        if topic != T.TACTILE or not isinstance(message, TactileFrame):
            return
        with self._lock:
            self._contexts[log_time_ns] = _Context(
                self._camera, self._pump, self._grip.value(log_time_ns)
            )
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
            if decision.guard_stop is not None:
                raise FillStopped(decision.guard_stop.reason, fault=decision.guard_stop.fault)
            return True
        return False

    @property
    def stop_estimate_ml(self) -> float | None:
        return None if self.pipeline.pump is None else self.pipeline.pump.stopped_at_ml

    @property
    def stop_step_ns(self) -> int | None:
        """Log time of the tactile frame whose estimate stopped the pump."""
        return None if self.pipeline.pump is None else self.pipeline.pump.stop_time_ns
