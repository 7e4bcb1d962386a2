"""What vt-label's dataset tests expect, computed from what the synthetic writer wrote, and the
logs they label."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from tests.support.labels import MS, S, Synth, write_trial, write_trials

SETTLE_NS = S // 2
TOL_NS = 50 * MS


def phase_at(synth: Synth, t: int) -> str:
    current = ""
    for pt, name in synth.phases:
        if pt <= t:
            current = name
    return current


def stable_frames(synth: Synth, *, settle_ns: int = SETTLE_NS) -> list[int]:
    """Indices of the tactile frames in the stable window (docs/dataset.md)."""
    hold0 = next(pt for pt, name in synth.phases if name in ("hold", "fill"))
    release = next(pt for pt, name in synth.phases if name == "release")
    return [
        i
        for i, t in enumerate(synth.tactile_ns)
        if hold0 + settle_ns <= t < release and phase_at(synth, t) in ("hold", "fill")
    ]


def expected_pairs(synth: Synth, tol_ns: int = TOL_NS) -> list[tuple[int, int]]:
    """(tactile index, camera index) by brute force: nearest within tolerance, earlier on ties."""
    out = []
    for i in stable_frames(synth):
        t = synth.tactile_ns[i]
        dists = [abs(c - t) for c in synth.camera_ns]
        j = int(np.argmin(dists))
        if dists[j] <= tol_ns:
            out.append((i, j))
    return out


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def snapshot(dataset: Path) -> dict[str, str]:
    """Every visible file of a dataset and its hash (the lock file excluded)."""
    return {
        p.relative_to(dataset).as_posix(): sha(p)
        for p in sorted(dataset.rglob("*"))
        if p.is_file() and not p.name.startswith(".")
    }


def write_dataset_logs(raw: Path) -> tuple[Path, dict[str, Synth]]:
    """Three simulated trials (a slip at 1.2 s, a camera gap at 1.6-2.0 s) under ``raw/sim``
    and two hardware ones (a fill, a static hold) under ``raw/hw``; by trial id."""
    synths = write_trials(raw / "sim", 3, slip_at_s=1.2, camera_gap=(1.6, 2.0))
    synths.append(
        write_trial(
            raw / "hw" / "hw_fill.mcap",
            trial_id="hw_fill",
            scenario="fill",
            rig="hardware",
            volume_ml=30.0,
            image_size=(640, 480),
            seed=11,
        )
    )
    synths.append(
        write_trial(raw / "hw" / "hw_static.mcap", trial_id="hw_static", rig="hardware", seed=12)
    )
    return raw, {s.trial_id: s for s in synths}
