"""vt-eval scores a late-fused model as the estimator serves it: where the touch is flagged as
novel (another skin), the volume is the image head's alone."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from replay.eval_cli import main as eval_main
from schemas.tactile import N_CHANNELS
from tests.support.train_cli import write_tiny_preset
from tests.support.training import one_thread, write_dataset
from training.cli import main as train_main

__all__ = ["one_thread"]


def test_flagged_touch_leaves_a_fused_model_its_image_head(tmp_path: Path) -> None:
    home = write_dataset(tmp_path / "home", n_trials=4, pairs_per_trial=4, image_size=24)
    # another skin: volumes read with other gains and signs (an empty cup reads the same: tared)
    gain = np.linspace(0.2, 1.0, N_CHANNELS) * np.tile([-2.0, 1.5, -1.0], 9)
    other = write_dataset(
        tmp_path / "other", n_trials=4, pairs_per_trial=4, image_size=24, seed=5,
        volumes_ml=[40.0, 80.0, 120.0, 150.0],
        channel_gain=gain, trial_prefix="other",
    )  # fmt: skip
    preset = write_tiny_preset(tmp_path / "tiny.toml")
    run = tmp_path / "run"
    argv = [str(home), "--out", str(run), "--preset", str(preset), "--folds", "2"]
    assert train_main([*argv, "--modality", "fused", "--task", "multi", "--threads", "1"]) == 0

    def score(variant: str, dataset: Path, name: str) -> dict:
        out = tmp_path / f"{name}.json"
        ckpt = run / variant / "model.ckpt"
        assert eval_main([str(dataset), "--model", str(ckpt), "--json", str(out), "-q"]) == 0
        return json.loads(out.read_text())

    fused = score("fused-multi", other, "fused-other")
    assert fused["novel_fraction"] == pytest.approx(1.0)
    vision = score("vision-multi", other, "vision-other")
    assert fused["mae_ml"] == pytest.approx(vision["mae_ml"], abs=0.05)
    touch = score("tactile-multi", other, "touch-other")
    assert abs(fused["mae_ml"] - touch["mae_ml"]) > 1.0  # not the touch's estimate
