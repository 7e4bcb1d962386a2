"""Waiting for a device to reach a state by reading it again and again."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

from schemas.errors import DeviceError

T = TypeVar("T")


def poll_until(
    read: Callable[[], T],
    done: Callable[[T], bool],
    *,
    timeout_s: float,
    period_s: float,
    timeout_error: Callable[[T], DeviceError],
) -> T:
    """Call ``read`` every ``period_s`` seconds until ``done`` holds for what it returned, and
    return that. After ``timeout_s`` seconds, raise ``timeout_error(last reading)``; ``read``
    raises itself to end the wait early (a fault, an overload)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = read()
        if done(value):
            return value
        if time.monotonic() > deadline:
            raise timeout_error(value)
        time.sleep(period_s)
