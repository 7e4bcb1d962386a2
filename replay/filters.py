"""A causal volume filter: a two-state Kalman filter that knows whether the pump runs.

The paper acts on each single-step estimate; its future work suggests using the time series.
:class:`VolumeKalman` does that with the smallest model that fits a fill: the state is
``x = [V, r]``, volume (ml) and fill rate (ml/s), and between tactile steps ``dt`` seconds apart

    V' = V + r dt + w_V,   r' = r + w_r,        w_V ~ N(0, q_V dt),  w_r ~ N(0, q_r dt)

while the pump runs. The pump state is known (it is commanded, and logged), so it enters as an
input rather than something to estimate: while the pump is off the rate is exactly zero
(``r = 0`` with zero variance), and when the pump switches on the rate restarts from the
commanded flow with variance ``(flow_prior_sd_fraction * flow)^2``. Each step's estimate is a
measurement ``z = V + v``, ``v ~ N(0, R)``. Equations, parameters and what the filter changes are in
docs/replay.md.

Causal by construction: the output at step k is computed from the estimates and pump states of
steps 0..k only; nothing is smoothed backwards. Off by default (``--filter`` turns it on), so the
paper's single-step behaviour stays the baseline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, slots=True)
class FilterConfig:
    measurement_sd_ml: float = 6.0
    """Standard deviation of one single-step estimate's error, ml (R = sd^2)."""
    volume_process_sd_ml: float = 1.0
    """Volume change not explained by the rate (sloshing, drips), ml per sqrt(s)."""
    rate_process_sd_ml_s: float = 1.0
    """Drift of the fill rate while the pump runs, ml/s per sqrt(s)."""
    flow_prior_sd_fraction: float = 0.5
    """How far the real flow may be from the commanded one when the pump starts (fraction)."""
    start_after_s: float = 1.0
    """The pipeline (:class:`replay.pipeline.Pipeline`) starts the filter at the first estimate
    this long after the cup began to be held (the fill's start), so that the estimates of a cup
    still settling from the lift do not become its initial state; until then the controllers
    act on the single-step estimate."""

    def __post_init__(self) -> None:
        for name in ("measurement_sd_ml", "volume_process_sd_ml", "rate_process_sd_ml_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")
        if not (math.isfinite(self.start_after_s) and self.start_after_s >= 0):
            raise ValueError(f"start_after_s must be >= 0, got {self.start_after_s}")
        if not (math.isfinite(self.flow_prior_sd_fraction) and self.flow_prior_sd_fraction >= 0):
            raise ValueError(
                f"flow_prior_sd_fraction must be >= 0, got {self.flow_prior_sd_fraction}"
            )


@dataclass(slots=True)
class VolumeKalman:
    """Filter one fill's estimates; call :meth:`update` once per tactile step, in time order."""

    config: FilterConfig = field(default_factory=FilterConfig)
    x: np.ndarray = field(default_factory=lambda: np.zeros(2))
    """State [volume ml, rate ml/s]."""
    p: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))
    last_time_ns: int | None = None
    pump_was_on: bool = False

    @property
    def volume_ml(self) -> float:
        return float(self.x[0])

    @property
    def rate_ml_s(self) -> float:
        return float(self.x[1])

    def _predict(self, dt_s: float, *, pump_on: bool, flow_ml_s: float) -> None:
        cfg = self.config
        if pump_on and not self.pump_was_on:
            # The pump just started: the rate restarts from what was commanded.
            self.x[1] = flow_ml_s
            self.p[1, :] = 0.0
            self.p[:, 1] = 0.0
            self.p[1, 1] = (cfg.flow_prior_sd_fraction * flow_ml_s) ** 2
        f = np.array([[1.0, dt_s], [0.0, 1.0]])
        self.x = f @ self.x
        self.p = f @ self.p @ f.T
        self.p[0, 0] += cfg.volume_process_sd_ml**2 * dt_s
        if pump_on:
            self.p[1, 1] += cfg.rate_process_sd_ml_s**2 * dt_s
        else:
            # A pump that is off delivers nothing: the rate is known to be zero.
            self.x[1] = 0.0
            self.p[1, :] = 0.0
            self.p[:, 1] = 0.0

    def update(
        self, estimate_ml: float, *, time_ns: int, pump_on: bool, flow_ml_s: float = 0.0
    ) -> float:
        """Fold in one step's estimate; returns the filtered volume, ml.

        ``pump_on`` / ``flow_ml_s``: the pump's state over the interval since the previous step
        (what it was commanded to, as logged). A non-finite estimate is skipped (prediction only).
        Raises ValueError if ``time_ns`` goes backwards.
        """
        if self.last_time_ns is None:
            if not math.isfinite(estimate_ml):
                return math.nan
            self.x = np.array([estimate_ml, flow_ml_s if pump_on else 0.0])
            rate_var = (self.config.flow_prior_sd_fraction * flow_ml_s) ** 2 if pump_on else 0.0
            self.p = np.diag([self.config.measurement_sd_ml**2, rate_var])
            self.last_time_ns = time_ns
            self.pump_was_on = pump_on
            return self.volume_ml
        if time_ns < self.last_time_ns:
            raise ValueError(f"time went backwards: {time_ns} < {self.last_time_ns} ns")
        dt_s = (time_ns - self.last_time_ns) / 1e9
        self._predict(dt_s, pump_on=pump_on, flow_ml_s=flow_ml_s)
        self.last_time_ns = time_ns
        self.pump_was_on = pump_on
        if math.isfinite(estimate_ml):
            h = np.array([1.0, 0.0])
            s = float(h @ self.p @ h) + self.config.measurement_sd_ml**2
            k = (self.p @ h) / s
            self.x = self.x + k * (estimate_ml - self.x[0])
            self.p = (np.eye(2) - np.outer(k, h)) @ self.p
        return self.volume_ml


def filter_series(
    estimates_ml: np.ndarray,
    times_ns: np.ndarray,
    pump_on: np.ndarray,
    flow_ml_s: np.ndarray,
    *,
    config: FilterConfig | None = None,
) -> np.ndarray:
    """Run a fresh :class:`VolumeKalman` over a whole series; returns the filtered volumes."""
    kf = VolumeKalman(config or FilterConfig())
    return np.array(
        [
            kf.update(float(z), time_ns=int(t), pump_on=bool(u), flow_ml_s=float(f))
            for z, t, u, f in zip(estimates_ml, times_ns, pump_on, flow_ml_s, strict=True)
        ]
    )
