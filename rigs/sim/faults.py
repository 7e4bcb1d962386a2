"""Sensor faults injected into a simulated trial (``[sim.faults]``, :class:`SimFaultsConfig`).

For testing the closed loop's fail-safes: a frozen skin, a silent skin, a second of glitched
skin frames, a frozen camera (docs/simulation.md, "Injected faults"). The faults act on what
the rig publishes, never on the physics or on the sensors' own generators: the skin computes
every frame as it would without faults (its noise, drift and sequence numbers run on), then a
frame is replaced (glitch, freeze) or left unpublished (silence); a frozen camera sends its
held JPEG instead of drawing a new frame. So outside the faults' windows a trial's streams are
those of the same seed without faults, and a config without faults is the rig without faults,
byte for byte.

Fault times count from the log time at which the trial's pump is first switched on (the first
``PumpState`` with ``on``); a window ``[start, start + length)`` holds the samples whose log
time falls in it. The glitch's draws come from the trial's own generator, ``faults`` (a named
sub-seed in the metadata).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Final

import numpy as np

from rigs.sim.config_sections import SimFaultsConfig
from schemas.tactile import N_TAXELS

GLITCH_S: Final = 1.0
"""How long a skin glitch lasts, s."""
GLITCH_MIN_TAXELS: Final = 2
"""Each glitched frame has this many to all nine taxels corrupted (6 to 27 channels)."""
UT_PER_LSB: Final = (0.150, 0.150, 0.242)
"""The MLX90393's sensitivity (x, y, z) at gain 7, resolution 0 (datasheet; the skin's noise
is stated in the same units)."""
FULL_SCALE_LSB: Final = (-32768, 32767)
"""The ends of the sensor's signed 16-bit output word: what a read shows when the field is
beyond the range (saturated), and what a word garbled on the bus shows when its high byte
reads as 0x80 or 0x7F."""


def full_scale_ut() -> np.ndarray:
    """``(2, 27)`` float32: each channel's negative and positive full scale, uT
    (-4915.2 / +4915.05 uT in x and y, -7929.9 / +7929.7 uT in z)."""
    sens = np.tile(np.asarray(UT_PER_LSB), N_TAXELS)
    return (np.asarray(FULL_SCALE_LSB, dtype=float)[:, None] * sens[None, :]).astype(np.float32)


_FULL_SCALE_UT: Final = full_scale_ut()


class TrialFaults:
    """The faults of one trial: when each begins, and what it does to a sample."""

    def __init__(self, cfg: SimFaultsConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng
        self.pump_on_ns: int | None = None
        """Log time at which the pump was first switched on; None until then."""
        self._held_flux: np.ndarray | None = None
        self._held_jpeg: bytes | None = None

    def pump_switched_on(self, t_ns: int) -> None:
        """The pump was switched on at ``t_ns``: the first call starts the faults' clock."""
        if self.pump_on_ns is None:
            self.pump_on_ns = t_ns

    def _within(self, after_s: float | None, length_s: float | None, t_ns: int) -> bool:
        """Whether ``t_ns`` lies in ``[start, start + length_s)`` (None: open-ended)."""
        if after_s is None or self.pump_on_ns is None:
            return False
        start_ns = self.pump_on_ns + round(after_s * 1e9)
        if t_ns < start_ns:
            return False
        return length_s is None or t_ns < start_ns + round(length_s * 1e9)

    def tactile(self, t_ns: int, flux: np.ndarray) -> np.ndarray | None:
        """The frame the skin publishes at ``t_ns`` for the frame it measured (``flux``, 27
        float32 uT), or None when it is silent."""
        cfg = self.cfg
        if self._within(cfg.skin_glitch_after_s, GLITCH_S, t_ns):
            flux = self._glitch(flux)
        if cfg.skin_freeze_after_s is not None:
            if self._within(cfg.skin_freeze_after_s, None, t_ns) and self._held_flux is not None:
                flux = self._held_flux
            else:
                self._held_flux = flux
        if self._within(cfg.skin_silent_after_s, cfg.skin_silent_s, t_ns):
            return None
        return flux

    def _glitch(self, flux: np.ndarray) -> np.ndarray:
        """A read over a loose bus line: some taxels' words garbled to either end of the range."""
        rng = self.rng
        count = int(rng.integers(GLITCH_MIN_TAXELS, N_TAXELS + 1))
        taxels = rng.choice(N_TAXELS, size=count, replace=False)
        channels = (3 * taxels[:, None] + np.arange(3)[None, :]).ravel()
        ends = rng.integers(0, 2, size=channels.size)
        out = flux.copy()
        out[channels] = _FULL_SCALE_UT[ends, channels]
        return out

    def camera(self, t_ns: int, frame: Callable[[], bytes]) -> bytes:
        """The JPEG the camera publishes at ``t_ns``: ``frame()`` (drawn and encoded), or,
        once frozen, the bytes of the last frame before."""
        after_s = self.cfg.camera_freeze_after_s
        if after_s is None:
            return frame()
        if self._within(after_s, None, t_ns) and self._held_jpeg is not None:
            return self._held_jpeg
        self._held_jpeg = frame()
        return self._held_jpeg
