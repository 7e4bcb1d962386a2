"""The estimator's inference runtimes: each agrees with fp32, the one used is recorded, a fill
counts the steps slower than the tactile period."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from labeling.contract import IMAGE_SIZE
from replay.cli import fill_main
from replay.estimator import Estimator
from schemas.errors import ConfigError
from schemas.metadata import MAX_VOLUME_ML
from tests.support.replay import FILLED, sim_tactile_checkpoint
from training.checkpoint import load_checkpoint, save_checkpoint
from training.inference import model_image
from training.runtime_names import AUTO, RUNTIMES
from training.runtimes import (
    auto_runtime,
    bf16_supported,
    fresh_model,
    onnx_available,
)

INPUT_PX = 32
TOLERANCE_ML = {"fp32": 0.0, "jit": 0.01, "onnx": 0.01, "bf16": 2.0, "jit-bf16": 2.0, "int8": 3.0}
"""Largest |runtime - fp32| volume, ml, on fresh weights (regression head outputs near 0.5 of
the 250 ml range): float32 runtimes differ in the summation order only; bf16 keeps 8 bits of
mantissa, int8 quantises the backbone."""


@pytest.fixture(scope="module")
def fresh(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A freshly initialised fused multi-task checkpoint at 32 px (fp32, as the paper preset)."""
    model, info = fresh_model(INPUT_PX, tactile_std_ut=50.0, label="test")
    with torch.no_grad():  # the volume mid-range, so that the clip at 0 hides no difference
        assert model.reg_head is not None
        model.reg_head.bias.fill_(0.5)
    path = tmp_path_factory.mktemp("runtimes") / "model.ckpt"
    save_checkpoint(path, model, info)
    return path


@pytest.fixture(scope="module")
def calibrated(fresh: Path) -> Path:
    """The same weights in a checkpoint that carries calibration images (other frames than
    those estimated below)."""
    model, info = load_checkpoint(fresh)
    images, _ = _observations(8, seed=2)
    path = fresh.with_name("calibrated.ckpt")
    save_checkpoint(
        path, model, info, calibration=torch.stack([model_image(im, info) for im in images])
    )
    return path


def _observations(n: int, seed: int = 1) -> tuple[list[np.ndarray], np.ndarray]:
    rng = np.random.default_rng(seed)
    images = [rng.integers(0, 256, (*IMAGE_SIZE, 3), dtype=np.uint8) for _ in range(n)]
    return images, rng.normal(0.0, 50.0, (n, 27)).astype(np.float32)


def _volumes(est: Estimator, images: list[np.ndarray], tactile: np.ndarray) -> np.ndarray:
    return np.array(
        [
            est.estimate(im, t, input_time_ns=0).volume_ml
            for im, t in zip(images, tactile, strict=True)
        ]
    )


def _runtimes() -> list[str]:
    return [r for r in RUNTIMES if r != "onnx" or onnx_available()]


@pytest.mark.parametrize("runtime", _runtimes())
def test_every_runtime_agrees_with_fp32_on_the_same_weights(calibrated: Path, runtime: str) -> None:
    images, tactile = _observations(6)
    reference = _volumes(Estimator.load(calibrated, threads=1, runtime="fp32"), images, tactile)
    est = Estimator.load(calibrated, threads=1, runtime=runtime)
    assert est.runtime == runtime
    got = _volumes(est, images, tactile)
    assert 20.0 < reference.mean() < MAX_VOLUME_ML - 20.0  # mid-range, not clipped
    np.testing.assert_allclose(got, reference, atol=TOLERANCE_ML[runtime], rtol=0)
    assert got.std() > 0 or reference.std() == 0


def test_auto_is_the_measured_choice_and_both_are_recorded(fresh: Path, calibrated: Path) -> None:
    cpu = torch.device("cpu")
    # calibration images in the checkpoint: int8, whatever precision it was evaluated in
    with_images = Estimator.load(calibrated, threads=1)
    assert with_images.runtime == auto_runtime(with_images.info, cpu, calibrated=True) == "int8"
    assert with_images.describe()["runtime"] == "int8"
    # without them (a checkpoint from before they were stored): the checkpoint's precision
    est = Estimator.load(fresh, threads=1)
    assert est.runtime == auto_runtime(est.info, cpu) == "fp32"  # an fp32 ckpt
    bf16_info = dataclasses.replace(est.info, autocast_bf16=True)
    assert auto_runtime(bf16_info, cpu) == ("jit-bf16" if bf16_supported(cpu) else "bf16")
    tactile = dataclasses.replace(
        bf16_info, config=dataclasses.replace(est.info.config, modality="tactile")
    )
    assert auto_runtime(tactile, cpu) == "bf16"  # its own precision: tracing buys nothing
    assert auto_runtime(tactile, cpu, calibrated=True) == "bf16"  # no backbone to quantise
    assert auto_runtime(bf16_info, torch.device("meta"), calibrated=True) == "bf16"  # no x86 int8
    assert AUTO not in RUNTIMES
    assert est.describe() == {
        "runtime": est.runtime,
        "threads": 1,
        "priority": "normal",
        "min_latency_s": 0.0,
    }


def test_an_unknown_runtime_is_a_config_error(fresh: Path) -> None:
    with pytest.raises(ConfigError, match="unknown runtime 'tensorrt'"):
        Estimator.load(fresh, runtime="tensorrt")
    with pytest.raises(
        ConfigError,
        match=r"--runtime int8: this checkpoint has no calibration images .* vt-train command again",
    ):
        Estimator.load(fresh, runtime="int8")


def test_vt_fill_refuses_an_unknown_runtime_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--model", str(tmp_path / "m.ckpt"), "--target", "20", "--out", str(tmp_path / "o")]
    with pytest.raises(SystemExit) as exited:  # a usage error, before anything is loaded
        fill_main([*argv, "--runtime", "tensorrt"])
    assert exited.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "tensorrt" in err
    assert not (tmp_path / "o").exists()


@pytest.fixture(scope="module")
def tactile_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return sim_tactile_checkpoint(tmp_path_factory.mktemp("fills"))


def _fill(ckpt: Path, root: Path, *extra: str) -> dict:
    summary = root / "summary.json"
    argv = [
        "--model", str(ckpt), "--target", "20", "--flow-ml-s", "10", "--hold-s", "0.2",
        "--out", str(root / "fills"), "--json", str(summary), "--threads", "1", "-q", *extra,
    ]  # fmt: skip
    assert fill_main(argv) in FILLED
    return json.loads(summary.read_text())


def test_a_fill_records_the_runtime_and_counts_no_missed_period_when_fast(
    tactile_ckpt: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    s = _fill(tactile_ckpt, tmp_path, "--runtime", "fp32")
    assert (s["runtime"], s["threads"], s["priority"], s["min_latency_s"]) == (
        "fp32",
        1,
        "normal",
        0.0,
    )
    run = s["runs_detail"][0]
    assert run["steps"] > 5 and run["period_ms"] == pytest.approx(100.0)
    assert run["step_ms"]["max"] < 100.0, "a tactile-only estimate takes milliseconds"
    assert s["missed_periods"] == run["missed_periods"] == 0
    out = capsys.readouterr().out
    assert "runtime fp32, 1 thread(s)" in out and "missed periods 0 of" in out


def test_a_slow_estimator_misses_every_period_and_the_fill_says_so(
    tactile_ckpt: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    s = _fill(tactile_ckpt, tmp_path, "--min-latency", "0.12")
    run = s["runs_detail"][0]
    assert s["min_latency_s"] == 0.12
    assert run["steps"] > 5 and run["step_ms"]["p50"] >= 120.0
    assert (
        run["missed_periods"] == run["steps"] == s["variants"]["grasp controller"]["missed_periods"]
    )
    assert s["missed_periods"] == run["steps"]
    out = capsys.readouterr().out
    assert f"missed tactile periods (a step slower than the period): {run['steps']}" in out
    assert "at least 0.12 s per estimate" in out


def _fifo_permitted() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except PermissionError:
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


def test_a_fifo_estimate_runs_under_sched_fifo_and_the_thread_returns_to_its_policy(
    fresh: Path,
) -> None:
    if not _fifo_permitted():
        with pytest.raises(ConfigError, match="SCHED_FIFO is not permitted"):
            Estimator.load(fresh, threads=1, priority="fifo")
        return
    with pytest.raises(ConfigError, match="--threads 1"):
        Estimator.load(fresh, threads=2, priority="fifo")
    est = Estimator.load(fresh, threads=1, priority="fifo")
    seen: list[int] = []
    forward = est.runner.forward if est.runner is not None else None
    assert forward is not None

    def spying(image: torch.Tensor | None, tactile: torch.Tensor | None) -> dict:
        seen.append(os.sched_getscheduler(0))
        return forward(image, tactile)

    est.runner = dataclasses.replace(est.runner, forward=spying)  # type: ignore[arg-type]
    images, tactile = _observations(1)
    est.estimate(images[0], tactile[0], input_time_ns=0)
    assert seen == [os.SCHED_FIFO] and os.sched_getscheduler(0) == os.SCHED_OTHER
    assert est.describe()["priority"] == "fifo"


def test_vt_fill_refuses_an_unknown_priority(tmp_path: Path) -> None:
    argv = ["--model", str(tmp_path / "m.ckpt"), "--target", "20", "--out", str(tmp_path / "o")]
    with pytest.raises(SystemExit) as exited:
        fill_main([*argv, "--priority", "highest"])
    assert exited.value.code == 2
