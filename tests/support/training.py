"""Tiny labeled datasets that follow labeling/contract.py exactly, for the training tests and
benchmark: each trial is a static grasp of one volume; its camera frames show a container whose
liquid column's height is proportional to the volume (with a little jitter and noise) and its
tactile frames respond linearly to the volume (with sensor noise); each trial carries a
pre-contact baseline near the skin's offset (or none)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from labeling.contract import (
    ARROW_SCHEMA,
    MANIFEST_NAME,
    TRIALS_DIR,
    Manifest,
    TrialEntry,
    n_classes,
    volume_to_label,
)
from schemas.tactile import N_CHANNELS


def draw_frame(
    volume_ml: float, max_volume_ml: float, size: int, rng: np.random.Generator
) -> np.ndarray:
    """A BGR frame: grey background, a container outline, a blue liquid column."""
    img = np.full((size, size, 3), 180, np.uint8)
    img = np.clip(img.astype(np.int16) + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8)
    dx = int(rng.integers(-size // 32, size // 32 + 1))
    left, right = size // 4 + dx, 3 * size // 4 + dx
    top, bottom = size // 8, 7 * size // 8
    cv2.rectangle(img, (left, top), (right, bottom), (60, 60, 60), max(1, size // 64))
    level = bottom - int((bottom - top) * volume_ml / max_volume_ml)
    if level < bottom:
        cv2.rectangle(img, (left + 1, level), (right - 1, bottom - 1), (200, 90, 30), -1)
    return img


def tactile_frame(
    volume_ml: float, rng: np.random.Generator, gain: np.ndarray, base: np.ndarray
) -> np.ndarray:
    return (base + gain * volume_ml + rng.normal(0, 2.0, N_CHANNELS)).astype(np.float32)


def write_dataset(
    root: Path,
    *,
    n_trials: int = 6,
    pairs_per_trial: int = 8,
    image_size: int = 48,
    max_volume_ml: float = 150.0,
    seed: int = 0,
    volumes_ml: list[float] | None = None,
    without_baseline: frozenset[int] = frozenset(),
    trial_prefix: str = "trial",
    channel_gain: np.ndarray | None = None,
    sensor_id: str = "",
) -> Path:
    """Write DATASET at ``root`` (manifest.json + trials/*.parquet); returns ``root``.

    ``without_baseline``: indices of trials with no pre-contact baseline (NaN, 0 frames);
    ``trial_prefix``: the trials are named ``<prefix>-000``, ...; ``channel_gain``: each
    channel's microtesla per ml (default: 0.2 to 1.0 across the channels), another skin unit's
    response; ``sensor_id``: the skin every trial was recorded with.
    """
    rng = np.random.default_rng(seed)
    baseline_rng = np.random.default_rng([seed, 1])  # its own stream: the pairs stay the same
    root = Path(root)
    (root / TRIALS_DIR).mkdir(parents=True, exist_ok=True)
    gain = np.linspace(0.2, 1.0, N_CHANNELS) if channel_gain is None else channel_gain
    base = rng.normal(0, 30, N_CHANNELS)
    if volumes_ml is None:
        volumes_ml = [float(v) for v in np.linspace(0, max_volume_ml, n_trials).round()]
    entries, all_tactile = [], []
    for t, volume in enumerate(volumes_ml):
        trial_id = f"{trial_prefix}-{t:03d}"
        baseline = (base + baseline_rng.normal(0, 2.0, N_CHANNELS)).astype(np.float32)
        if t in without_baseline:
            baseline = np.full(N_CHANNELS, np.nan, np.float32)
        rows: dict[str, list] = {f.name: [] for f in ARROW_SCHEMA}
        for i in range(pairs_per_trial):
            ok, jpeg = cv2.imencode(".jpg", draw_frame(volume, max_volume_ml, image_size, rng))
            assert ok
            tactile = tactile_frame(volume, rng, gain, base)
            all_tactile.append(tactile)
            t_ns = 1_700_000_000_000_000_000 + t * 10**10 + i * 10**8
            for name, value in (
                ("trial_id", trial_id),
                ("pair_index", i),
                ("log_time_ns", t_ns),
                ("image_time_ns", t_ns - 5_000_000),
                ("image_jpeg", jpeg.tobytes()),
                ("tactile_ut", tactile.tolist()),
                ("tactile_baseline_ut", baseline.tolist()),
                ("volume_ml", volume),
                ("label", volume_to_label(volume, max_volume_ml)),
                ("volume_source", "simulator"),
                ("phase", "hold"),
                ("grip_force_n", 10.0),
                ("flags", ""),
                ("scenario", "static"),
                ("pump_on", False),
                ("pump_flow_ml_s", 0.0),
                ("grip_command_force_n", 12.0),
            ):
                rows[name].append(value)
        file = f"{TRIALS_DIR}/{trial_id}.parquet"
        table = pa.Table.from_pydict(rows, schema=ARROW_SCHEMA)
        # the image column as the labeler stores it: uncompressed, PLAIN (labeling/store.py)
        others = [f.name for f in ARROW_SCHEMA if f.name != "image_jpeg"]
        pq.write_table(
            table,
            root / file,
            compression={"image_jpeg": "NONE", **dict.fromkeys(others, "SNAPPY")},
            use_dictionary=others,
        )
        entries.append(
            TrialEntry(
                trial_id=trial_id,
                file=file,
                source_log=f"raw/{trial_id}.mcap",
                sha256="0" * 64,
                status="complete",
                scenario="static",
                n_pairs=pairs_per_trial,
                n_tactile=pairs_per_trial,
                n_unpaired=0,
                n_filtered=0,
                pairing_rate=1.0,
                volume_source="simulator",
                counts={"baseline_frames": 0 if t in without_baseline else 6},
                sensor_id=sensor_id,
            )
        )
    values = np.stack(all_tactile)
    manifest = Manifest(
        format_version="1.0",
        max_volume_ml=max_volume_ml,
        n_classes=n_classes(max_volume_ml),
        image_size=(image_size, image_size),
        trials=entries,
        tactile_mean=values.mean(0).tolist(),
        tactile_std=values.std(0).tolist(),
        n_pairs=len(values),
    )
    (root / MANIFEST_NAME).write_text(manifest.to_json(), encoding="utf-8")
    return root


@pytest.fixture(autouse=True, scope="module")
def one_thread() -> Iterator[None]:
    """Two intra-op threads on two shared cores spin while the other is descheduled; one
    thread is several times cheaper when other work runs beside the tests. Import it into a
    test module to apply it there."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
