"""The simulated rig's devices: thin adapters that send each command to the running trial's
world at the current simulated time (SI units: m, m/s, N, ml/s).

They implement the device interfaces of :mod:`rigs.rig` for :class:`rigs.sim.rig.SimRig`,
which owns the world and publishes their samples.
"""

from __future__ import annotations

import math
from typing import Protocol

from rigs.sim.config import SimConfig
from rigs.sim.world import World
from schemas.errors import ConfigError


class SimDeviceHost(Protocol):
    """What the devices need of their rig (:class:`rigs.sim.rig.SimRig`)."""

    config: SimConfig

    @property
    def world(self) -> World | None: ...

    def world_or_fail(self) -> World: ...

    def publish_pump_state(self, source: str) -> None: ...


class SimCamera:
    def __init__(self, rig: SimDeviceHost) -> None:
        cam = rig.config.camera
        self.enabled = cam.enabled
        """False on a camera-free rig: nothing is published on the camera topic."""
        self.width = cam.width
        self.height = cam.height
        self.fps = cam.fps


class SimTactile:
    def __init__(self, rig: SimDeviceHost) -> None:
        self.sensor_id = rig.config.skin.skin_id
        self.rate_hz = rig.config.skin.rate_hz

    @property
    def bad_frames(self) -> int:
        return 0


class SimGripper:
    """Commands reach the simulated jaws at the current simulated time."""

    def __init__(self, rig: SimDeviceHost) -> None:
        self._rig = rig

    def command(self, *, position_m: float, speed_m_s: float, force_n: float) -> None:
        """Move towards ``position_m`` (opening, 0 = closed) at ``speed_m_s``, regulating the
        grip force to ``force_n`` once on the cup (plus the trial's force perturbation)."""
        self._rig.world_or_fail().gripper.command(
            position_m=position_m, speed_m_s=speed_m_s, force_n=force_n
        )

    def open(self) -> None:
        self._rig.world_or_fail().gripper.open()

    @property
    def max_force_n(self) -> float:
        return self._rig.config.gripper.max_force_n

    @property
    def max_opening_m(self) -> float:
        return self._rig.config.gripper.stroke_mm * 1e-3

    @property
    def nominal_force_n(self) -> float:
        """The grip force the protocol commands when a trial does not set one."""
        return self._rig.config.gripper.nominal_force_n


class SimPump:
    def __init__(self, rig: SimDeviceHost) -> None:
        self._rig = rig

    def set(self, *, on: bool, flow_ml_s: float | None = None, source: str = "protocol") -> None:
        """Switch the pump; ``flow_ml_s`` (clamped to the pump's range) changes the commanded
        flow, None keeps it. Publishes PumpState when the commanded state changes."""
        rig = self._rig
        world = rig.world_or_fail()
        if world.pump.command(world.t, on=on, flow_ml_s=flow_ml_s):
            rig.publish_pump_state(source)

    @property
    def flow_ml_s(self) -> float:
        world = self._rig.world
        return (
            world.pump.flow_ml_s if world is not None else self._rig.config.pump.nominal_flow_ml_s
        )

    @property
    def calibration_tolerance_frac(self) -> float:
        return self._rig.config.pump.calibration_tolerance_frac


class SimArm:
    def __init__(self, rig: SimDeviceHost) -> None:
        self._rig = rig

    def lift(self, height_m: float) -> None:
        """Raise the gripper to ``height_m`` above its grasp pose (minimum-jerk move)."""
        finite(height_m, "arm lift height_m")
        world = self._rig.world_or_fail()
        world.arm.z.move_to(world.t, height_m)

    def lower(self) -> None:
        """Return to the grasp pose: the cup back on the table."""
        world = self._rig.world_or_fail()
        for axis in (world.arm.x, world.arm.y, world.arm.z):
            axis.move_to(world.t, 0.0)

    def move(self, *, dx_m: float = 0.0, dy_m: float = 0.0, dz_m: float = 0.0) -> None:
        """Move relative to the current target pose."""
        world = self._rig.world_or_fail()
        for axis, d, name in (
            (world.arm.x, dx_m, "dx_m"),
            (world.arm.y, dy_m, "dy_m"),
            (world.arm.z, dz_m, "dz_m"),
        ):
            finite(d, f"arm move {name}")
            if d != 0.0:
                axis.move_to(world.t, axis.target_m + d)


def finite(v: float, name: str) -> None:
    """Raise a ConfigError unless ``v`` is a finite int or float (``name`` says which value)."""
    if not isinstance(v, int | float) or not math.isfinite(v):
        raise ConfigError(f"{name} must be a finite number, got {v!r}")
