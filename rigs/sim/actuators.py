"""Actuator models of the simulated rig: arm trajectories, pump flow, gripper jaw motion.

Each model is advanced by the world once per physics step; commands change targets only, so a
command takes effect at the current simulated time and is carried out with the actuator's
dynamics. SI units (m, s, ml/s, N) unless a name says mm.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from rigs.sim.config import SimArmConfig, SimGripperConfig, SimPumpConfig
from schemas.errors import ConfigError


class NormalStream:
    """Standard normal draws from one generator, fetched in blocks (cheap per-step noise)."""

    def __init__(self, rng: np.random.Generator, block: int = 4096) -> None:
        self._rng = rng
        self._block = block
        self._buf: list[float] = []
        self._i = 0

    def __call__(self) -> float:
        if self._i >= len(self._buf):
            self._buf = self._rng.standard_normal(self._block).tolist()
            self._i = 0
        v = self._buf[self._i]
        self._i += 1
        return v


# -- arm --------------------------------------------------------------------------------------


class MinJerkAxis:
    """One Cartesian axis following quintic (minimum-jerk) segments.

    A new target starts a segment from the current position, velocity and acceleration, so a
    retarget mid-move is smooth. The duration honours the speed and acceleration limits of a
    minimum-jerk profile (peak speed 1.875 D/T, peak acceleration 5.774 D/T^2).
    """

    __slots__ = ("_c", "_t0", "_t1", "_target", "a_max", "v_max")

    def __init__(self, position_m: float, *, v_max: float, a_max: float) -> None:
        self.v_max = v_max
        self.a_max = a_max
        self._target = position_m
        self._t0 = 0.0
        self._t1 = 0.0
        self._c = (position_m, 0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def target_m(self) -> float:
        return self._target

    def moving(self, t: float) -> bool:
        return t < self._t1

    def move_to(self, t: float, target_m: float) -> None:
        p0, v0, a0 = self.state(t)
        d = target_m - p0
        self._target = target_m
        if abs(d) < 1e-9 and abs(v0) < 1e-9 and abs(a0) < 1e-9:
            self._c = (target_m, 0.0, 0.0, 0.0, 0.0, 0.0)
            self._t0 = self._t1 = t
            return
        T = max(
            0.1,
            math.sqrt(5.7735 * abs(d) / self.a_max),
            1.875 * abs(d) / self.v_max,
            2.0 * abs(v0) / self.a_max,
        )
        c3 = (20 * d - 12 * v0 * T - 3 * a0 * T * T) / (2 * T**3)
        c4 = (-30 * d + 16 * v0 * T + 3 * a0 * T * T) / (2 * T**4)
        c5 = (12 * d - 6 * v0 * T - a0 * T * T) / (2 * T**5)
        self._c = (p0, v0, 0.5 * a0, c3, c4, c5)
        self._t0 = t
        self._t1 = t + T

    def state(self, t: float) -> tuple[float, float, float]:
        """Position (m), velocity (m/s), acceleration (m/s^2) at time ``t``."""
        if t >= self._t1:
            return self._target, 0.0, 0.0
        c0, c1, c2, c3, c4, c5 = self._c
        s = t - self._t0
        p = c0 + s * (c1 + s * (c2 + s * (c3 + s * (c4 + s * c5))))
        v = c1 + s * (2 * c2 + s * (3 * c3 + s * (4 * c4 + s * 5 * c5)))
        a = 2 * c2 + s * (6 * c3 + s * (12 * c4 + s * 20 * c5))
        return p, v, a


class ArmModel:
    """The tool's offset from the grasp pose, m (x along the grasp axis, z up)."""

    def __init__(self, cfg: SimArmConfig) -> None:
        kw = {"v_max": cfg.max_speed_m_s, "a_max": cfg.max_acceleration_m_s2}
        self.x = MinJerkAxis(0.0, **kw)
        self.y = MinJerkAxis(0.0, **kw)
        self.z = MinJerkAxis(0.0, **kw)
        self.lateral_coupling = cfg.lateral_coupling

    def moving(self, t: float) -> bool:
        return self.x.moving(t) or self.y.moving(t) or self.z.moving(t)


# -- pump -------------------------------------------------------------------------------------


_WANDER_EVERY = 6
"""Steps between updates of the pump's slow flow wander."""


class PumpModel:
    """Peristaltic pump: command latency, first-order ramp, roller pulsation, slow wander.

    ``step`` returns the flow leaving the nozzle (ml/s); the fall to the surface and the
    exact volume bookkeeping are the world's.
    """

    def __init__(self, cfg: SimPumpConfig, rng: np.random.Generator, normal: NormalStream) -> None:
        self.cfg = cfg
        self.on = False
        self.flow_ml_s = cfg.nominal_flow_ml_s
        """Commanded flow (what PumpState reports)."""
        self.calibration = 1.0 + cfg.calibration_sd_frac * float(rng.standard_normal())
        self._phase = float(rng.uniform(0.0, 2.0 * math.pi))
        self._normal = normal
        self._pending: deque[tuple[float, float]] = deque()
        self._target = 0.0
        self.motor_ml_s = 0.0
        self._wander = 0.0
        self._steps = 0

    def command(self, t: float, *, on: bool, flow_ml_s: float | None) -> bool:
        """Apply a command at time ``t``; True if the commanded state changed."""
        changed = on != self.on
        if flow_ml_s is not None:
            if not math.isfinite(flow_ml_s) or flow_ml_s < 0:
                raise ConfigError(f"pump flow_ml_s must be a finite number >= 0, got {flow_ml_s!r}")
            flow = min(max(flow_ml_s, self.cfg.min_flow_ml_s), self.cfg.max_flow_ml_s)
            changed = changed or flow != self.flow_ml_s
            self.flow_ml_s = flow
        if on and not self.on:
            latency = self.cfg.on_latency_s
        elif self.on and not on:
            latency = self.cfg.off_latency_s
        else:
            latency = 0.0
        self.on = on
        target = self.flow_ml_s * self.calibration if on else 0.0
        self._pending.append((t + latency, target))
        return changed

    def step(self, t: float, dt: float) -> float:
        pending = self._pending
        while pending and pending[0][0] <= t:
            self._target = pending.popleft()[1]
        cfg = self.cfg
        self.motor_ml_s += (self._target - self.motor_ml_s) * (dt / (cfg.ramp_time_constant_s + dt))
        if self._target == 0.0 and self.motor_ml_s < 1e-3 * cfg.max_flow_ml_s:
            self.motor_ml_s = 0.0
            return 0.0
        self._steps += 1
        if self._steps % _WANDER_EVERY == 0:
            tau = cfg.flow_noise_time_constant_s
            h = _WANDER_EVERY * dt
            self._wander += (
                -self._wander * h / tau
                + cfg.flow_noise_frac * math.sqrt(2 * h / tau) * self._normal()
            )
        pulse = 1.0 + cfg.pulsation_frac * math.sin(
            2 * math.pi * cfg.pulsation_hz * t + self._phase
        )
        return max(0.0, self.motor_ml_s * (1.0 + self._wander) * pulse)


# -- gripper ----------------------------------------------------------------------------------


class GripperModel:
    """Jaw opening ``q_mm`` between the pad surfaces; moves at the commanded speed, and once
    in contact regulates the grip force to the setpoint with time constant ``tau``.

    The applied setpoint is the command plus the trial's force perturbation (the gripper's
    force accuracy), clamped to the gripper's range.
    """

    def __init__(self, cfg: SimGripperConfig, *, perturbation_n: float) -> None:
        self.cfg = cfg
        self.perturbation_n = perturbation_n
        self.q_mm = cfg.stroke_mm
        self.target_mm = cfg.stroke_mm
        self.speed_mm_s = cfg.max_speed_m_s * 1e3
        self.force_cmd_n = 0.0
        self.setpoint_n = 0.0

    def command(self, *, position_m: float, speed_m_s: float, force_n: float) -> None:
        for name, v in (("position_m", position_m), ("speed_m_s", speed_m_s), ("force_n", force_n)):
            if not math.isfinite(v):
                raise ConfigError(f"gripper {name} must be finite, got {v!r}")
        if force_n < 0:
            raise ConfigError(f"gripper force_n must be >= 0, got {force_n!r}")
        cfg = self.cfg
        self.target_mm = min(max(position_m * 1e3, 0.0), cfg.stroke_mm)
        self.speed_mm_s = min(max(speed_m_s, cfg.min_speed_m_s), cfg.max_speed_m_s) * 1e3
        self.force_cmd_n = min(force_n, cfg.max_force_n)
        self.setpoint_n = min(max(self.force_cmd_n + self.perturbation_n, 0.0), cfg.max_force_n)

    def open(self) -> None:
        self.target_mm = self.cfg.stroke_mm
        self.speed_mm_s = self.cfg.max_speed_m_s * 1e3

    def step(self, dt: float, *, force_n: float, stiffness_n_per_mm: float) -> None:
        """Advance the jaws given the current contact force and its slope dF/d(closing)."""
        q = self.q_mm
        target = self.target_mm
        if force_n > 0.0 and target < q:
            v = -(self.setpoint_n - force_n) / (self.cfg.force_time_constant_s * stiffness_n_per_mm)
            v = min(max(v, -self.speed_mm_s), self.cfg.max_speed_m_s * 1e3)
        elif target < q:
            v = -self.speed_mm_s
        elif target > q:
            v = self.speed_mm_s
        else:
            return
        q_new = q + v * dt
        if (v < 0 and q_new < target) or (v > 0 and target > q and q_new > target):
            q_new = target
        self.q_mm = min(max(q_new, 0.0), self.cfg.stroke_mm)
