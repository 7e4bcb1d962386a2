"""Drivers for the real rig: OpenCV camera, serial tactile skin, serial pump, Robotiq 2F-85
over Modbus RTU, UR arm over RTDE (optional), serial balance (optional), and the
:class:`HardwareRig` that bundles them. ``rigs.hardware.emulators`` emulates the serial and
Modbus devices on pseudo-terminals, for tests and dry runs."""

from rigs.hardware.clock import MonotonicClock
from rigs.hardware.rig import HardwareRig

__all__ = ["HardwareRig", "MonotonicClock"]
