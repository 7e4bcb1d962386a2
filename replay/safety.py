"""What stops a pour that cannot be trusted: the estimate against the pump, and the sensors.

The pump law (:class:`replay.controllers.PumpController`) stops the pump when the estimate
reaches the target; it has no way to know that the estimate is wrong. :class:`PourGuard` runs
beside it on every fill step and says when the pump must stop for another reason, in words
that go into the log's events and outcome and the fill's summary:

- **the estimate disagrees with the pump.** Two independent measures of one quantity are
  cross-checked, as industrial dosing checks a flow meter against a scale: the estimate, and the
  volume at the fill's start plus the commanded flow integrated over the fill (what the pump
  has delivered, known to its stated calibration tolerance, :attr:`rigs.rig.Pump.
  calibration_tolerance_frac`). They may part by ``tolerance x delivered`` (the pump) plus
  ``band_ml`` (the estimate's own error: twice the checkpoint's interval half-width); beyond
  that on :data:`DISAGREE_STEPS` consecutive steps (1 s at 10 Hz, so the transient of the
  jet's first impact does not count) the pump stops. A model that underestimates, or a frozen
  or drifting sensor, then stops the pour instead of running to the safety limit.
- **a frozen sensor.** A Hall element's noise (1.5-2.4 uT on the simulated skin, several LSB on
  a real one) makes two consecutive frames with all 27 values identical practically
  impossible; :data:`FROZEN_FRAMES` identical frames in a row are a stream that repeats its
  last frame (a hung firmware, a driver that re-sends a stale buffer). The same for the
  camera: the JPEG bytes of the newest frame unchanged over :data:`FROZEN_FRAMES` tactile steps
  (9 camera periods at 30 Hz) are a frozen camera.
- **an unfamiliar estimate.** :data:`NOVEL_STEPS` consecutive estimates flagged as novel by the
  checkpoint's novelty calibration (:mod:`training.novelty`): the model is being asked about
  input unlike anything it was trained on (another skin, a damaged one), and its volume is not
  to be poured on.

A silent sensor is the protocol's to catch (no frame within
:attr:`recorder.protocol.ProtocolConfig.tactile_timeout_s`), since no step reaches the guard.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Final

import numpy as np

from replay.estimator import Estimator

DISAGREE_STEPS: Final = 10
"""Consecutive fill steps on which the estimate and the pump must part before the pump stops."""
FROZEN_FRAMES: Final = 3
"""Identical consecutive frames (all 27 values; the camera's JPEG bytes) that make a frozen
sensor."""
NOVEL_STEPS: Final = 5
"""Consecutive novel estimates (0.5 s at 10 Hz) that stop the pump."""
DEFAULT_BAND_ML: Final = 10.0
"""The estimate's band when the checkpoint states no interval, ml."""


@dataclass(frozen=True, slots=True)
class GuardStop:
    """Why the guard stops the pump."""

    reason: str
    fault: bool
    """A sensor failed (rather than an estimate the loop does not trust)."""


@dataclass(slots=True)
class PourCheck:
    """The estimate against the pump's delivered volume (see the module docstring)."""

    start_ml: float
    """Volume in the cup when the fill started, ml."""
    tolerance_frac: float
    """The pump's stated calibration tolerance, fraction of the delivered volume."""
    band_ml: float
    """The estimate's own band, ml."""
    steps: int = DISAGREE_STEPS
    _apart: int = 0

    def allowed_ml(self, delivered_ml: float) -> float:
        return self.tolerance_frac * max(delivered_ml, 0.0) + self.band_ml

    def step(self, estimate_ml: float, delivered_ml: float) -> GuardStop | None:
        """None while they agree (or the estimate is missing); a stop once they have parted
        on :attr:`steps` consecutive steps."""
        if not math.isfinite(estimate_ml):
            return None
        expected = self.start_ml + delivered_ml
        allowed = self.allowed_ml(delivered_ml)
        self._apart = self._apart + 1 if abs(estimate_ml - expected) > allowed else 0
        if self._apart < self.steps:
            return None
        side = "below" if estimate_ml < expected else "above"
        return GuardStop(
            f"estimate disagrees with the pump: {estimate_ml:.1f} ml estimated, "
            f"{expected:.1f} ml delivered by the pump ({side} it by more than the "
            f"{allowed:.1f} ml allowed, for {self.steps} steps)",
            fault=False,
        )


@dataclass(slots=True)
class _Repeats:
    """How many consecutive values were identical to the one before."""

    last: bytes | None = None
    count: int = 0

    def add(self, value: bytes | None) -> int:
        if value is None:
            return self.count
        self.count = self.count + 1 if value == self.last else 1
        self.last = value
        return self.count


@dataclass(slots=True)
class PourGuard:
    """The fill's safety checks, step by step; :meth:`step` returns the first stop, once."""

    check: PourCheck | None
    """The cross-check against the pump (None: no pump state to check against)."""
    watch_tactile: bool = True
    """The model reads the skin: a frozen skin stops the pump."""
    watch_camera: bool = False
    """The model reads the camera: a frozen camera stops the pump."""
    novel_steps: int = NOVEL_STEPS
    stopped: GuardStop | None = None
    _tactile: _Repeats = field(default_factory=_Repeats)
    _camera: _Repeats = field(default_factory=_Repeats)
    _novel: int = 0

    @property
    def camera_frozen(self) -> bool:
        """The newest camera frame has been the same for :data:`FROZEN_FRAMES` steps or more."""
        return self._camera.count >= FROZEN_FRAMES

    def sensors(self, tactile_ut: np.ndarray, image: bytes | None) -> GuardStop | None:
        """A frozen sensor at this fill step (call on every fill step, in log order, with the
        raw tactile frame and the newest camera frame's bytes)."""
        frames = self._tactile.add(np.ascontiguousarray(tactile_ut, np.float32).tobytes())
        if self.watch_tactile and frames >= FROZEN_FRAMES:
            return GuardStop(
                f"tactile sensor frozen: {frames} identical frames in a row", fault=True
            )
        shots = self._camera.add(image)
        if self.watch_camera and shots >= FROZEN_FRAMES:
            return GuardStop(
                f"camera frozen: the same frame at {shots} tactile steps in a row", fault=True
            )
        return None

    def step(
        self,
        *,
        sensor_stop: GuardStop | None,
        estimate_ml: float,
        novel: bool,
        delivered_ml: float,
    ) -> GuardStop | None:
        """The stop this fill step calls for (None: none, or one was already returned):
        ``sensor_stop`` (:meth:`sensors` of the step), then the novelty run, then the
        cross-check."""
        if self.stopped is not None:
            return None
        stop = sensor_stop
        if stop is None:
            self._novel = self._novel + 1 if novel else 0
            if self._novel >= self.novel_steps:
                stop = GuardStop(
                    f"estimate unfamiliar: {self._novel} consecutive estimates flagged as novel "
                    "(the model was not trained on input like this; another skin?)",
                    fault=False,
                )
        if stop is None and self.check is not None:
            stop = self.check.step(estimate_ml, delivered_ml)
        self.stopped = stop
        return stop


def pour_guard(
    *,
    uses_tactile: bool,
    uses_image: bool,
    interval_ml: float | None,
    start_ml: float,
    tolerance_frac: float,
    late_fused: bool = False,
) -> PourGuard:
    """The guard of a fill by a model with these inputs and interval, from ``start_ml`` with a
    pump of this stated tolerance: the band is twice the interval's half-width
    (:data:`DEFAULT_BAND_ML` without one). A late-fused model (``late_fused``) carries on from
    its touch head when the camera freezes, so a frozen camera does not stop it."""
    band = DEFAULT_BAND_ML if interval_ml is None else 2.0 * interval_ml
    return PourGuard(
        PourCheck(start_ml=start_ml, tolerance_frac=tolerance_frac, band_ml=band),
        watch_tactile=uses_tactile,
        watch_camera=uses_image and not late_fused,
    )


def guard_for(estimator: Estimator, *, start_ml: float, tolerance_frac: float) -> PourGuard:
    """:func:`pour_guard` for the model an estimator serves (what vt-fill and vt-replay run)."""
    return pour_guard(
        uses_tactile=estimator.uses_tactile,
        uses_image=estimator.uses_image,
        interval_ml=estimator.interval_ml,
        start_ml=start_ml,
        tolerance_frac=tolerance_frac,
        late_fused=estimator.late_fused,
    )
