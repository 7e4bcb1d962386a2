"""Data-parallel training: ``torchrun`` with two CPU processes on the gloo backend."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.train_cli import write_tiny_preset
from tests.support.training import write_dataset


@pytest.mark.slow
def test_torchrun_two_gloo_processes_train_in_step(tmp_path: Path) -> None:
    dataset = write_dataset(tmp_path / "ds", n_trials=4, pairs_per_trial=4, image_size=24)
    preset = write_tiny_preset(tmp_path / "tiny.toml")
    # one fused network trained across the two processes (the paper's concatenation)
    preset.write_text(preset.read_text() + 'fusion = "concat"\n', encoding="utf-8")
    run = tmp_path / "run"
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
        "-m", "training.cli", str(dataset), "--out", str(run), "--preset", str(preset),
        "--modality", "fused", "--task", "multi", "--folds", "2", "--device", "cpu", "--no-final",
        "--epochs", "1",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    res = subprocess.run(
        cmd, capture_output=True, text=True, timeout=240, env=env, cwd=Path(__file__).parents[2]
    )
    assert res.returncode == 0, res.stderr[-3000:]
    record = json.loads((run / "run.json").read_text())
    assert record["world_size"] == 2
    # only rank 0 prints progress: one line per epoch of each fold (2 folds, 1 epoch)
    assert res.stderr.count("held-out mae") == 2, res.stderr
    fold = json.loads((run / "fused-multi" / "fold0" / "metrics.json").read_text())
    # every held-out frame evaluated once across the two processes (sharded, then summed)
    assert fold["metrics"]["n_test"] == 8
    # each epoch covers the 8 training frames split over both processes
    assert [h["train_images"] for h in fold["history"]] == [8]
    assert (
        json.loads((run / "metrics.json").read_text())["rows"]["multi-task"]["fused"]["folds"] == 2
    )
