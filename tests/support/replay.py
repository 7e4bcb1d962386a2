"""Tiny checkpoints and logs for the replay tests, made through the real training API.

A checkpoint here is trained, not faked: a small labeled dataset (tests/support/training.py, which
follows the dataset contract), :func:`training.train.fit` for one epoch at a 16 px input, and
:func:`training.checkpoint.save_checkpoint`. One is trained per test session and reused.
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from labeling.contract import n_classes
from training.checkpoint import save_checkpoint
from training.data import load_dataset
from training.ddp import DistContext
from training.model import ModelConfig
from training.presets import cpu
from training.train import FitSpec, fit

_FIXTURE_SCHEDULE: dict[str, float] = {"warmup_epochs": 0.0, "warm_lr_scale": 0.1}
"""The schedule the fixture models were written for (no warm-up; the ridge-started weights at
a tenth of the rate), whatever the ``cpu`` preset's is: a few epochs on two trials must give a
model whose output moves with each of its inputs."""

BIN = Path(sys.executable).parent

FILLED = (0, 1)
"""vt-fill's exit codes when it ran its fills: 1 when the pump's guard or bound stopped one
early. The tiny test models underestimate at some volumes, and tests of the batch machinery
do not judge the model (tests/replay/test_replay_safety.py judges the stops)."""
_CACHE: dict[tuple[str, str, int], Path] = {}


def tiny_checkpoint(
    root: Path, *, modality: str = "fused", task: str = "multi", input_size: int = 16
) -> Path:
    """Train a tiny model under ``root`` (once per session per variant); returns model.ckpt."""
    key = (modality, task, input_size)
    if key in _CACHE:
        return _CACHE[key]
    from tests.support.training import write_dataset

    folder = root / f"{modality}-{task}-{input_size}"
    dataset = write_dataset(folder / "dataset", n_trials=6, pairs_per_trial=6, image_size=24)
    return _fit_and_save(
        key,
        dataset,
        folder,
        modality=modality,
        task=task,
        seed=3,
        label="replay-test",
        epochs=1,
        batch_size=12,
        input_size=input_size,
    )


def _fit_and_save(
    key: tuple[str, str, int],
    dataset: Path,
    folder: Path,
    *,
    modality: str,
    task: str,
    seed: int,
    label: str,
    **preset: Any,
) -> Path:
    """Fit ``modality-task`` on every pair of ``dataset`` on the CPU (the CPU preset with
    ``preset``'s changes, no frame sampling), save ``folder/model.ckpt`` and cache it."""
    data = load_dataset(dataset)
    spec = FitSpec(
        variant=f"{modality}-{task}",
        config=ModelConfig(modality, task, n_classes(data.manifest.max_volume_ml)),  # type: ignore[arg-type]
        preset=replace(
            cpu(),
            frames_per_trial=None,
            eval_frames_per_trial=None,
            bf16_cpu=False,
            channels_last=False,
            num_workers=0,
            **{**_FIXTURE_SCHEDULE, **preset},
        ),
        seed=seed,
        device=torch.device("cpu"),
        autocast=False,
        show_progress=False,
    )
    rows = np.arange(len(data.pairs))
    model, info, _ = fit(data, rows, None, spec=spec, label=label, ctx=DistContext())
    path = folder / "model.ckpt"
    save_checkpoint(path, model, info)
    _CACHE[key] = path
    return path


def rewrite_checkpoint(src: Path, dst: Path, *, info: dict | None = None, **meta: str) -> Path:
    """Copy a checkpoint with its header's metadata changed (``info`` fields and/or top-level
    keys such as ``format_version``), keeping the tensors."""
    data = src.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    md = header["__metadata__"]
    if info:
        raw = json.loads(md["info"])
        raw.update(info)
        md["info"] = json.dumps(raw, sort_keys=True)
    md.update(meta)
    head = json.dumps(header, separators=(",", ":")).encode()
    head += b" " * (-len(head) % 8)
    dst.write_bytes(struct.pack("<Q", len(head)) + head + data[8 + n :])
    return dst


def run_cli(name: str, *args: str | Path, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """Run a console script from this venv."""
    return subprocess.run(
        [str(BIN / name), *map(str, args)], capture_output=True, text=True, timeout=timeout
    )


def rrd_entities(path: Path) -> dict[str, dict[str, int]]:
    """Rows per entity and data column of an .rrd, read back with ``rerun rrd print``."""
    res = run_cli("rerun", "rrd", "print", path)
    assert res.returncode == 0, res.stderr
    rows: dict[str, dict[str, int]] = {}
    for line in res.stdout.splitlines():
        # Chunk(chunk_...) with 10 rows (2.8 KiB) - /tactile/bx - data columns: [Scalars:scalars]
        if not line.startswith("Chunk(") or " - data columns: [" not in line:
            continue
        head, entity, tail = line.split(" - ", 2)
        count = int(head.split(" with ")[1].split(" rows")[0])
        columns = tail.removeprefix("data columns: [").removesuffix("]").split()
        per_entity = rows.setdefault(entity.strip(), {})
        for column in columns:
            per_entity[column] = per_entity.get(column, 0) + count
    return rows


def record_sim_fill(
    out: Path, *, seed: int = 2, fill_to_ml: float = 40, camera: bool = True
) -> Path:
    """One open-loop fill to ``fill_to_ml`` ml at 15 ml/s on the simulated rig, held 0.5 s,
    recorded into the folder ``out`` by vt-record's batch API (with the camera by default, so
    it can be labeled); returns the trial's log."""
    from recorder.batch import run_batch
    from recorder.config import RecordConfig

    cfg = RecordConfig(
        out=out, rig="sim", trials=1, seed=seed, fill_to_ml=fill_to_ml, flow_ml_s=15, hold_s=0.5,
        quiet=True, camera=camera,
    )  # fmt: skip
    assert not run_batch(cfg).error
    return out / "trial_0000.mcap"


def sim_tactile_checkpoint(root: Path) -> Path:
    """A tactile-only regression model trained on two open-loop fills of the simulated rig (once
    per session): vt-record's batch API, vt-label, then :func:`training.train.fit`, 40 epochs in
    a few seconds. Good enough to close the loop on the simulator, not to measure accuracy."""
    key = ("sim-tactile", "reg", 0)
    if key in _CACHE:
        return _CACHE[key]
    from labeling.cli import main as label_main
    from recorder.batch import run_batch
    from recorder.config import RecordConfig

    folder = root / "sim-tactile"
    raw = folder / "raw"
    run_batch(
        RecordConfig(
            out=raw, rig="sim", trials=2, seed=1, fill_to_ml=100, flow_ml_s=15, hold_s=0.5,
            quiet=True,
        )
    )  # fmt: skip
    assert label_main([str(raw), "--out", str(folder / "dataset"), "-q"]) == 0
    return _fit_and_save(
        key,
        folder / "dataset",
        folder,
        modality="tactile",
        task="reg",
        seed=5,
        label="replay-sim",
        epochs=40,
        batch_size=16,
        lr=0.01,
        milestones=(),
    )


def tared_checkpoint(src: Path, dataset: Path, dst: Path) -> Path:
    """A copy of a raw-input tactile checkpoint that declares the ``tared`` input, with the
    statistics of the tared values of ``dataset`` (its training data): the weights see
    ``(x - baseline - mean_tared) / std_tared``, close to the raw model's ``(x - mean) / std``
    where the baselines are alike, so it estimates about as the raw model does. What it tests
    is the plumbing (the baseline the estimator captures and passes to the preprocessing), not
    a tared model's accuracy."""
    pairs = load_dataset(dataset).pairs
    tared = pairs.tactile_ut - pairs.tactile_baseline_ut
    assert np.isfinite(tared).all()
    mean, std = tared.mean(0), np.maximum(tared.std(0), 1e-3)
    info = {"tactile_input": "tared", "tactile_mean": mean.tolist(), "tactile_std": std.tolist()}
    return rewrite_checkpoint(src, dst, info=info)


def with_interval(src: Path, dst: Path, half_width_ml: float, level: float = 0.9) -> Path:
    """A copy of a checkpoint that carries a split-conformal half-width."""
    return rewrite_checkpoint(
        src, dst, info={"interval_ml": half_width_ml, "interval_level": level}
    )


def sim_grip_checkpoint(root: Path) -> Path:
    """A tactile-only regression model on the simulated fills of :func:`sim_tactile_checkpoint`
    whose tactile branch also reads the gripper's measured force (28 inputs), a few epochs of
    :func:`training.train.fit` (once per session)."""
    key = ("sim-grip", "reg", 28)
    if key in _CACHE:
        return _CACHE[key]
    dataset = sim_tactile_checkpoint(root).parent / "dataset"
    data = load_dataset(dataset)
    preset = replace(
        cpu(),
        warmup_epochs=_FIXTURE_SCHEDULE["warmup_epochs"],
        warm_lr_scale=_FIXTURE_SCHEDULE["warm_lr_scale"],
        epochs=10,
        batch_size=16,
        lr=0.01,
        milestones=(),
        frames_per_trial=None,
        eval_frames_per_trial=None,
        bf16_cpu=False,
        channels_last=False,
        num_workers=0,
    )
    n = n_classes(data.manifest.max_volume_ml)
    spec = FitSpec(
        variant="tactile-reg",
        config=ModelConfig("tactile", "reg", n, tactile_inputs=28),
        preset=preset,
        seed=5,
        device=torch.device("cpu"),
        autocast=False,
        show_progress=False,
    )
    rows = np.arange(len(data.pairs))
    model, info, _ = fit(data, rows, None, spec=spec, label="replay-grip", ctx=DistContext())
    path = root / "sim-grip" / "model.ckpt"
    path.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(path, model, info)
    _CACHE[key] = path
    return path
