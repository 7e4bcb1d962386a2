"""Emulated devices on pseudo-terminals, speaking the same bytes as the real ones.

They let the drivers be tested end to end (and a rig config be dry-run) without hardware:
:class:`PtyDevice` is the device end of a pseudo-terminal whose ``path`` the driver opens;
:class:`NullModem` joins two pseudo-terminals for programs that open a port themselves (the
pymodbus server). Unplugging a device is closing its end.
"""

from rigs.hardware.emulators.pty import NullModem, PtyDevice
from rigs.hardware.emulators.robotiq import Robotiq2F85Emulator, Robotiq2F85Model
from rigs.hardware.emulators.serial_devices import PumpEmulator, ScaleEmulator, TactileEmulator
from rigs.hardware.emulators.video import write_test_video

__all__ = [
    "NullModem",
    "PtyDevice",
    "PumpEmulator",
    "Robotiq2F85Emulator",
    "Robotiq2F85Model",
    "ScaleEmulator",
    "TactileEmulator",
    "write_test_video",
]
