"""Opening serial ports with errors that name the device and say what to check."""

from __future__ import annotations

import serial

from schemas.errors import DeviceError

try:
    from termios import error as _termios_error
except ImportError:  # not POSIX
    _SERIAL_ERRORS: tuple[type[BaseException], ...] = (serial.SerialException, OSError)
else:
    _SERIAL_ERRORS = (serial.SerialException, OSError, _termios_error)

SERIAL_ERRORS = _SERIAL_ERRORS
"""What a serial port raises when its device goes away (flushes raise ``termios.error``)."""


def open_serial(
    what: str,
    port: str,
    *,
    baudrate: int,
    timeout_s: float,
    parity: str = serial.PARITY_NONE,
    stopbits: int = 1,
) -> serial.Serial:
    """Open ``port`` (8 data bits) or raise :class:`DeviceError` naming ``what`` (e.g. "pump").

    ``timeout_s`` is the read timeout; writes time out after the same interval. The port is
    opened exclusively (a second recorder on the same port fails here, not mid-trial).
    """
    try:
        return serial.Serial(
            port,
            baudrate=baudrate,
            bytesize=serial.EIGHTBITS,
            parity=parity,
            stopbits=stopbits,
            timeout=timeout_s,
            write_timeout=timeout_s,
            exclusive=True,
        )
    except (serial.SerialException, OSError, ValueError) as exc:
        raise DeviceError(
            f"{what}: cannot open serial port {port}: {error_text(exc)} "
            f"(is it plugged in, and is your user in the 'dialout' group?)"
        ) from None


def error_text(exc: BaseException) -> str:
    """The first line of an exception's message, for one-line errors."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
