"""A Universal Robots arm over RTDE (the ``ur_rtde`` package, imported only when used).

The arm starts each trial at the grasp pose (taught by the operator); :meth:`URArm.lift`,
:meth:`URArm.lower` and :meth:`URArm.move` are linear moves (``moveL``) relative to it, and
nothing moves further than ``max_lift_m`` from it.
"""

from __future__ import annotations

import importlib
import math
from typing import Any

from rigs.hardware.config import ArmConfig
from schemas.errors import DeviceError

_MISSING_PACKAGE = (
    "arm: the ur_rtde package is not installed; install it with pip install 'vt-liquid[ur]' "
    "or remove [arm] from the rig config"
)


class URArm:
    """Implements :class:`rigs.rig.Arm`. Poses are ``[x, y, z, rx, ry, rz]`` (m, rad)."""

    def __init__(self, config: ArmConfig) -> None:
        self.config = config
        self._control: Any = None
        self._receive: Any = None
        self._grasp_pose: list[float] | None = None

    @property
    def name(self) -> str:
        return f"arm (UR at {self.config.host})"

    def connect(self) -> None:
        if self._control is not None:
            return
        try:
            rtde_control = importlib.import_module("rtde_control")
            rtde_receive = importlib.import_module("rtde_receive")
        except ImportError:
            raise DeviceError(_MISSING_PACKAGE) from None
        host = self.config.host
        try:
            self._receive = rtde_receive.RTDEReceiveInterface(host, self.config.frequency_hz)
            self._control = rtde_control.RTDEControlInterface(host)
        except RuntimeError as exc:
            self.close()
            raise DeviceError(
                f"{self.name}: cannot connect over RTDE ({exc}); is the arm on, in remote "
                f"control mode and reachable?"
            ) from None

    def mark_grasp_pose(self) -> None:
        """Take the current tool pose as the grasp pose the moves are relative to."""
        self._grasp_pose = self._pose()

    def lift(self, height_m: float) -> None:
        if not 0.0 <= height_m <= self.config.max_lift_m:
            raise DeviceError(
                f"{self.name}: lift of {height_m:g} m outside 0..{self.config.max_lift_m:g} m "
                f"(max_lift_m in [arm])"
            )
        target = list(self._grasp())
        target[2] += height_m
        self._move_to(target)

    def lower(self) -> None:
        self._move_to(list(self._grasp()))

    def move(self, *, dx_m: float = 0.0, dy_m: float = 0.0, dz_m: float = 0.0) -> None:
        target = self._pose()
        target[0] += dx_m
        target[1] += dy_m
        target[2] += dz_m
        grasp = self._grasp()
        distance = math.dist(target[:3], grasp[:3])
        if distance > self.config.max_lift_m:
            raise DeviceError(
                f"{self.name}: move would end {distance:.3f} m from the grasp pose, beyond "
                f"max_lift_m = {self.config.max_lift_m:g} m"
            )
        self._move_to(target)

    def close(self) -> None:
        control, self._control = self._control, None
        receive, self._receive = self._receive, None
        try:
            if control is not None:
                control.stopScript()
                control.disconnect()
        finally:
            if receive is not None:
                receive.disconnect()

    def _grasp(self) -> list[float]:
        if self._grasp_pose is None:
            self._grasp_pose = self._pose()
        return self._grasp_pose

    def _pose(self) -> list[float]:
        if self._receive is None:
            raise DeviceError(f"{self.name}: not connected")
        return [float(v) for v in self._receive.getActualTCPPose()]

    def _move_to(self, pose: list[float]) -> None:
        if self._control is None:
            raise DeviceError(f"{self.name}: not connected")
        if not self._control.moveL(pose, self.config.speed_m_s, self.config.accel_m_s2):
            raise DeviceError(
                f"{self.name}: moveL to {[round(v, 4) for v in pose]} failed "
                f"(protective stop or unreachable pose?)"
            )
