"""lerobot itself reads a vt-export and trains ACT on it (bench/lerobot_check.py).

lerobot pins its own torch and is no dependency of this project: the check runs with the
interpreter of a virtual environment that has it, named by ``VT_LEROBOT_PYTHON`` (see
docs/export.md), and is skipped without one."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
LEROBOT_PYTHON = os.environ.get("VT_LEROBOT_PYTHON", "")

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not LEROBOT_PYTHON or not Path(LEROBOT_PYTHON).is_file(),
        reason="VT_LEROBOT_PYTHON names no interpreter with lerobot installed",
    ),
]


def test_lerobot_loads_the_export_and_trains_act_on_it() -> None:
    done = subprocess.run(
        [sys.executable, "bench/lerobot_check.py", "--lerobot-python", LEROBOT_PYTHON],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    for step in ("1. metadata", "2. delta_timestamps", "3. ACT", "4. lerobot-train"):
        assert step in done.stdout, done.stdout
    assert "padded [True, False, False]" in done.stdout
