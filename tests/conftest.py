"""Fixtures shared across the test packages: a short recorded sim trial, the hardware rig on
emulated devices. The factories behind them live in tests/support/."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from tests.support.hardware import EmulatedBench, start_emulated_bench

if TYPE_CHECKING:
    from rigs.hardware import HardwareRig
    from tests.support.sim import Recording


@pytest.fixture
def emulated_bench(tmp_path: Path) -> Iterator[EmulatedBench]:
    """The emulated devices of a hardware rig (camera video, skin, pump, balance, gripper)."""
    with start_emulated_bench(tmp_path) as bench:
        yield bench


@pytest.fixture
def hardware_rig(emulated_bench: EmulatedBench) -> Iterator[HardwareRig]:
    """A connected :class:`HardwareRig` on :func:`emulated_bench`; disconnected afterwards."""
    from rigs.hardware import HardwareRig
    from rigs.hardware.config import load_rig_config

    rig = HardwareRig(load_rig_config(emulated_bench.config))
    rig.connect()
    try:
        yield rig
    finally:
        rig.disconnect()


@pytest.fixture(scope="session")
def short_sim_trial() -> Recording:
    """A static 50 ml sim trial (seed 1, 0.5 s hold) run by the recorder's protocol, with all
    it published. Shared by the tests of one session: read it, never change it."""
    from tests.support.sim import drive_trial, new_rig

    return drive_trial(new_rig(), volume_ml=50.0, seed=1, hold_s=0.5)
