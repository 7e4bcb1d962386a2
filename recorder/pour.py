"""The pour's bounds: what stops a closed-loop fill whatever its controller says, the pump's
delivered volume it is measured by, and the exception a controller stops the pump with.

:func:`check_fill_target` is the one rule for the target a fill may be given, in every command
that takes one. :func:`fill_bound_ml` bounds the commanded volume relative to the target (the target plus the
pump's stated calibration tolerance), :func:`fill_safety_limit_ml` relative to the labelled
range; the protocol stops the fill at the lower of the two. :class:`PumpIntegral` is the
commanded flow integrated over rig time, the volume both are compared with.
"""

from __future__ import annotations

import math

from rigs.rig import Rig
from schemas.errors import ConfigError
from schemas.messages import PumpState
from schemas.metadata import MAX_VOLUME_ML
from schemas.topics import PUMP_STATE


class FillStopped(Exception):
    """Raised by a fill controller to stop the pump for a safety reason (the estimate disagrees
    with the pump, is unfamiliar, or a sensor froze): the fill ends with the pump off and
    ``fill_stop`` ``"safety"``, the reason goes into an event and the trial's outcome, and the
    trial goes on to its hold and release, so the cup is set down as after any fill."""

    def __init__(self, reason: str, *, fault: bool = False) -> None:
        super().__init__(reason)
        self.reason = reason
        self.fault = fault
        """A sensor failed (a ``FAULT`` event, which ends the log's stable part), rather than
        an estimate the loop does not trust (an annotation)."""


def check_fill_target(
    target_ml: float,
    *,
    start_ml: float = 0.0,
    max_volume_ml: float = MAX_VOLUME_ML,
    what: str = "--target-ml",
) -> None:
    """Refuse a fill target that is not above the start volume or exceeds the labelled range
    ``max_volume_ml`` (the largest volume the labels, the models and the pour's bounds know):
    the rule of ``vt-record --fill-to-ml``, ``vt-fill --target-ml``, ``vt-replay --target-ml``
    and the trial protocol. :class:`ConfigError` naming ``what`` (the option)."""
    if not (math.isfinite(target_ml) and start_ml < target_ml <= max_volume_ml):
        raise ConfigError(
            f"{what} {target_ml:g} must lie above the start volume ({start_ml:g} ml) and at most "
            f"{max_volume_ml:g} ml, the labelled range"
        )


def fill_bound_ml(target_ml: float, start_ml: float, tolerance_frac: float) -> float:
    """The commanded volume (start excluded) that stops a closed-loop fill to ``target_ml``
    whatever its controller says: what the target needs, ``target - start``, times 1 + the
    pump's stated calibration tolerance. A pump delivering less than told within its tolerance
    still reaches the target; a controller that never stops pours at most the tolerance over it
    (the fixed :func:`fill_safety_limit_ml` bounds the labelled range as well)."""
    return max(target_ml - start_ml, 0.0) * (1.0 + tolerance_frac)


def fill_safety_limit_ml(max_volume_ml: float, tolerance_frac: float) -> float:
    """The commanded volume (start included) that stops a closed-loop fill whatever its
    controller says: the labelled range (the largest target) times 1 + the pump's calibration
    tolerance (:attr:`rigs.rig.Pump.calibration_tolerance_frac`), so that a pump delivering less
    than told does not stop a right estimate short of a target near the top. The cup must hold
    this times 1 + the tolerance (simulated: 150 x 1.12 x 1.12 = 188 ml, 247 to the brim)."""
    return max_volume_ml * (1.0 + tolerance_frac)


class PumpIntegral:
    """Integrates the commanded flow (ml/s) over rig time while the pump is on.

    On and flow are read from the newest published ``PumpState`` (a controller may change
    them), falling back to the pump's own ``flow_ml_s`` while none has been published."""

    def __init__(self, rig: Rig, flow_ml_s: float) -> None:
        self._rig = rig
        self._last_ns = rig.clock.now_ns()
        self.ml = 0.0
        self.flow_ml_s = flow_ml_s

    def _state(self) -> tuple[bool, float]:
        latest = self._rig.latest(PUMP_STATE)
        if latest is not None and isinstance(latest[1], PumpState):
            return latest[1].on, latest[1].commanded_flow_ml_s
        pump = self._rig.pump
        return True, pump.flow_ml_s if pump is not None else 0.0

    def update(self) -> None:
        now = self._rig.clock.now_ns()
        on, flow = self._state()
        if on:
            self.ml += flow * (now - self._last_ns) / 1e9
            self.flow_ml_s = flow
        self._last_ns = now
