"""``vt-train``: a whole tiny run, its outputs and resumption; bad input exits 2 with one line."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tests.support.errors import assert_one_line_error
from tests.support.training import write_dataset
from training.checkpoint import load_checkpoint
from training.cli import main
from training.experiment import ExperimentPlan
from training.train import FitSpec


def _one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str], match: str) -> None:
    code = main(argv)
    err = capsys.readouterr().err
    line = assert_one_line_error(code, err, match)
    assert err.count("\n") == 1 and line.startswith("vt-train: error: "), err


@pytest.mark.slow
def test_a_tiny_run_writes_table_records_checkpoints_and_resumes(
    tiny_dataset: Path, tiny_preset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    concat = tmp_path / "concat.toml"  # a fused model trained as one network, the paper's way
    concat.write_text(tiny_preset.read_text() + 'fusion = "concat"\n', encoding="utf-8")
    argv = [
        str(tiny_dataset),
        "--out",
        str(run),
        "--preset",
        str(concat),
        "--modality",
        "fused",
        "--task",
        "multi",
        "--folds",
        "2",
        "--seed",
        "5",
    ]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "fused-multi fold 1/2 epoch 2/2" in err and "held-out mae" in err

    table = (run / "table.md").read_text()
    assert "| task \\ input | vision | tactile | fused |" in table
    first = table.split("| task \\ input")[1].split("\n\n")[0]  # Table 1; others may follow
    rows = [line for line in first.splitlines() if line.startswith("| ") and "input" not in line]
    assert [r.split("|")[1].strip() for r in rows] == ["classification", "regression", "multi-task"]
    assert rows[2].split("|")[3].strip() == "-" and "±" in rows[2].split("|")[4]

    metrics = json.loads((run / "metrics.json").read_text())
    cell = metrics["rows"]["multi-task"]["fused"]
    assert cell["folds"] == 2 and len(cell["per_fold"]) == 2 and cell["mae_ml_se"] is not None
    for k in range(2):
        fold = json.loads((run / "fused-multi" / f"fold{k}" / "metrics.json").read_text())
        assert fold["metrics"]["mae_ml"] == cell["per_fold"][k]["mae_ml"]
        assert len(fold["history"]) == 2 and len(fold["test_trials"]) == 2
        assert not (run / "fused-multi" / f"fold{k}" / "last.pt").exists()
    assert (run / "fused-multi" / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    record = json.loads((run / "run.json").read_text())
    assert record["seed"] == 5 and record["config"]["split"] == "grouped"
    assert len(record["dataset"]["manifest_sha256"]) == 64
    assert record["software"]["vt_liquid"] and record["software"]["torch"]
    diffs = record["preset_differences_from_paper"]
    assert diffs["input_size"] == {"paper": 224, "used": 16} and diffs["epochs"]["paper"] == 100

    _, info = load_checkpoint(run / "fused-multi" / "model.ckpt")
    assert info.variant == "fused-multi" and info.n_train_pairs == 16 and info.seed == 5
    assert info.dataset_sha256 == record["dataset"]["manifest_sha256"]

    # the same command again resumes: everything is done, nothing retrains
    before = (run / "fused-multi" / "model.ckpt").stat().st_mtime_ns
    assert main(argv) == 0
    assert "epoch" not in capsys.readouterr().err
    assert (run / "fused-multi" / "model.ckpt").stat().st_mtime_ns == before
    assert "resumed_at" in json.loads((run / "run.json").read_text())
    # another configuration in the same folder is refused
    _one_line_error(capsys, [*argv[:-1], "6"], "another configuration")


def test_bad_datasets_exit_2_with_one_line(
    tiny_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = ["--out", str(tmp_path / "run")]
    _one_line_error(capsys, [str(tmp_path / "absent"), *out], "no such dataset folder")
    empty = tmp_path / "empty"
    empty.mkdir()
    _one_line_error(capsys, [str(empty), *out], "no manifest.json")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "manifest.json").write_text('{"dataset_version": "7.0"}')
    _one_line_error(capsys, [str(foreign), *out], "dataset version '7.0'")
    (foreign / "manifest.json").write_text("[1, 2")
    _one_line_error(capsys, [str(foreign), *out], "not a vt-liquid manifest")

    broken = tmp_path / "broken"
    write_dataset(broken, n_trials=2, pairs_per_trial=2, image_size=24)
    victim = sorted((broken / "trials").glob("*.parquet"))[0]
    pq.write_table(pa.table({"trial_id": ["trial-000"], "volume_ml": ["lots"]}), victim)
    _one_line_error(capsys, [str(broken), *out], "column 'pair_index' missing")
    victim.unlink()
    _one_line_error(capsys, [str(broken), *out], "which is missing")
    assert not (tmp_path / "run").exists()


def test_bad_options_exit_2_with_one_line(
    tiny_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = [str(tiny_dataset), "--out", str(tmp_path / "run")]
    _one_line_error(capsys, [*base, "--modality", "sonar"], "--modality: invalid choice: 'sonar'")
    _one_line_error(capsys, [*base, "--folds", "1"], "at least 2 folds")
    _one_line_error(capsys, [*base, "--folds", "9"], "4 trials cannot make 9 grouped folds")
    _one_line_error(capsys, [*base, "--preset", "fast"], "--preset 'fast'")
    _one_line_error(capsys, [*base, "--epochs", "0"], "--epochs 0")
    _one_line_error(capsys, [*base, "--pretrained", str(tmp_path / "none.pth")], "no such file")
    _one_line_error(capsys, [*base, "--folds", "two"], "invalid int value")
    bad = tmp_path / "bad.toml"
    bad.write_text('base = "cpu"\nlearning_rate = 3\n')
    _one_line_error(capsys, [*base, "--preset", str(bad)], "unknown fields ['learning_rate']")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("mine")
    _one_line_error(
        capsys, [str(tiny_dataset), "--out", str(tmp_path / "junk")], "holds no vt-train run"
    )
    assert (tmp_path / "junk" / "notes.txt").read_text() == "mine"


@pytest.mark.slow
def test_the_console_script_exits_2_on_a_missing_dataset(tmp_path: Path) -> None:
    exe = Path(sys.executable).parent / "vt-train"
    res = subprocess.run(
        [str(exe), str(tmp_path / "absent"), "--out", str(tmp_path / "r")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and "no such dataset folder" in res.stderr


def test_threads_explicit_recorded_or_the_idle_cores(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os
    from dataclasses import replace

    import torch

    from training import experiment
    from training.cli import TrainConfig
    from training.ddp import DistContext
    from training.experiment import _choose_threads

    plan = TrainConfig(dataset=tmp_path / "ds", out=tmp_path / "run").resolve(DistContext())
    assert _choose_threads(replace(plan, threads=3)) == 3
    monkeypatch.setattr(torch, "get_num_threads", lambda: 4)
    for busy, threads in ((0.2, 4), (1.6, 2), (9.0, 1)):
        monkeypatch.setattr(experiment, "busy_cores", lambda busy=busy: busy)
        assert _choose_threads(plan) == threads
    assert 0.0 <= experiment.busy_cores(0.05) <= (os.cpu_count() or 1)
    plan.out.mkdir()
    (plan.out / "run.json").write_text('{"torch_threads": 7}')
    assert _choose_threads(plan) == 7  # a resumed run keeps its count: results depend on it


def test_the_cpu_presets_docstring_names_every_difference_from_the_paper() -> None:
    from training.presets import cpu, differences_from_paper

    diffs = differences_from_paper(cpu())
    assert {"backbone", "image_window", "epochs", "optimizer", "frames_per_trial"} <= diffs.keys()
    assert "bf16_cpu" not in diffs  # fp32, as the paper: no bf16 units on AVX2-only CPUs
    doc = cpu.__doc__ or ""
    assert [f for f in diffs if f"``{f}``" not in doc] == []


def test_the_cpu_presets_larger_rate_leaves_the_ridge_started_weights_at_theirs() -> None:
    from training.presets import cpu

    p = cpu()
    # the image branch warms up to 3e-3 over the first epoch; a poly2 branch's regression
    # weights, started at the ridge law, keep the 1e-4 they were measured at
    assert p.lr_at(0, 0.5) == pytest.approx(0.5 * p.lr) and p.lr_at(1) == pytest.approx(3e-3)
    assert p.lr * p.warm_lr_scale == pytest.approx(1e-4)


def test_the_schedule_steps_at_milestones_and_warms_up() -> None:
    from dataclasses import replace

    from training.presets import paper

    p = paper()
    assert [p.lr_at(e) for e in (0, 39, 40, 69, 70)] == pytest.approx(
        [1e-3, 1e-3, 1e-4, 1e-4, 1e-5]
    )
    w = replace(p, warmup_epochs=2.0)
    assert w.lr_at(0, 0.5) == pytest.approx(2.5e-4) and w.lr_at(1, 1.0) == pytest.approx(1e-3)


# -- the tactile input ------------------------------------------------------------------------

_PLAN_TAKES_TACTILE = "tactile_inputs" in {f.name for f in fields(ExperimentPlan)}
_SPEC_TAKES_TACTILE = "tactile_input" in {f.name for f in fields(FitSpec)}
needs_plan_inputs = pytest.mark.skipif(
    not _PLAN_TAKES_TACTILE, reason="training.experiment.ExperimentPlan has no tactile_inputs"
)
needs_spec_input = pytest.mark.skipif(
    not _SPEC_TAKES_TACTILE, reason="training.train.FitSpec has no tactile_input"
)


@needs_plan_inputs
def test_tactile_option_chooses_the_inputs_to_train(tiny_dataset: Path, tmp_path: Path) -> None:
    from training.cli import TrainConfig
    from training.ddp import DistContext

    def inputs(**kw: object) -> tuple[str, ...]:
        cfg = TrainConfig(dataset=tiny_dataset, out=tmp_path / "run", **kw)  # type: ignore[arg-type]
        return cfg.resolve(DistContext()).tactile_inputs

    assert inputs() == ("tared",)  # the default
    assert inputs(tactile="raw") == ("raw",)
    assert inputs(tactile="all") == ("tared", "raw")  # the tared variants keep the plain names
    assert not (tmp_path / "run").exists()


@needs_plan_inputs
def test_tared_on_trials_without_a_baseline_is_refused_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    old = write_dataset(
        tmp_path / "old", n_trials=4, pairs_per_trial=2, without_baseline=frozenset({0, 2})
    )
    out = ["--out", str(tmp_path / "run")]
    _one_line_error(capsys, [str(old), *out], "2 of 4 trials have no pre-contact baseline")
    _one_line_error(capsys, [str(old), *out, "--tactile", "all"], "use --tactile raw")
    _one_line_error(capsys, [str(old), *out, "--tactile", "sideways"], "--tactile 'sideways'")
    assert not (tmp_path / "run").exists()
    from training.cli import TrainConfig
    from training.ddp import DistContext

    # the raw input, or models that do not read the skin, need no baseline
    raw = TrainConfig(dataset=old, out=tmp_path / "run", tactile="raw").resolve(DistContext())
    assert raw.tactile_inputs == ("raw",)
    vision = TrainConfig(dataset=old, out=tmp_path / "run", modality="vision")
    assert vision.resolve(DistContext()).modalities == ("vision",)


@pytest.mark.slow
@needs_plan_inputs
@needs_spec_input
def test_a_run_with_both_tactile_inputs_records_each_in_its_checkpoint(
    tiny_dataset: Path, tiny_preset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run, preset = tmp_path / "run", str(tiny_preset)
    argv = [str(tiny_dataset), "--out", str(run), "--preset", preset, "--modality", "tactile"]
    assert main([*argv, "--task", "reg", "--folds", "2", "--tactile", "all"]) == 0
    record = json.loads((run / "run.json").read_text())
    assert record["config"]["tactile_inputs"] == ["tared", "raw"]
    _, tared = load_checkpoint(run / "tactile-reg" / "model.ckpt")
    _, raw = load_checkpoint(run / "tactile-reg-raw" / "model.ckpt")
    assert (tared.tactile_input, raw.tactile_input) == ("tared", "raw")
    assert tared.tactile_mean != raw.tactile_mean  # each the statistics of its own input
    assert "tactile (raw)" in (run / "table.md").read_text()


@pytest.mark.slow
def test_a_late_fused_run_weighs_its_heads_by_the_other_folds_and_serves_that_weight(
    tiny_dataset: Path, tiny_preset: Path, tmp_path: Path
) -> None:
    """Late fusion: each fold's volumes are its two heads' at the weight chosen on the other
    folds' held-out errors; the all-data checkpoint carries the weight over all folds and
    predicts with it."""
    import numpy as np
    import torch

    from training.held_out import HeldOut, late_fusion_weight, late_weights

    preset = tmp_path / "late.toml"
    preset.write_text(tiny_preset.read_text() + 'fusion = "late"\n', encoding="utf-8")
    run = tmp_path / "run"
    argv = [str(tiny_dataset), "--out", str(run), "--preset", str(preset), "--folds", "2"]
    assert main([*argv, "--modality", "fused", "--task", "all", "--seed", "5"]) == 0
    held = [HeldOut.load(run / "fused-multi" / f"fold{k}" / "predictions.npz") for k in (0, 1)]
    assert all(h is not None and h.heads_ml is not None for h in held)
    folds = [h for h in held if h is not None]
    per_fold, overall = late_weights(folds)
    for k, h in enumerate(folds):
        other = folds[1 - k]
        assert h.heads_ml is not None and other.heads_ml is not None
        touch, image = (other.heads_ml[n] - other.true_ml for n in ("touch", "image"))
        assert h.fusion_weight == pytest.approx(late_fusion_weight(touch, image))
        assert h.fusion_weight == pytest.approx(per_fold[k])
        mix = h.heads_ml["touch"] + per_fold[k] * (h.heads_ml["image"] - h.heads_ml["touch"])
        np.testing.assert_allclose(h.pred_ml, np.clip(mix, 0, 150))
        record = json.loads((run / "fused-multi" / f"fold{k}" / "metrics.json").read_text())
        assert record["metrics"]["mae_ml"] == pytest.approx(np.abs(h.pred_ml - h.true_ml).mean())
        assert record["fusion_weight"] == pytest.approx(per_fold[k])
    weights = json.loads((run / "metrics.json").read_text())["fusion_weights"]
    assert set(weights) == {"fused-reg", "fused-multi"}
    assert weights["fused-multi"]["per_fold"] == pytest.approx(per_fold)
    assert weights["fused-multi"]["all_folds"] == pytest.approx(overall)
    assert f"fused-multi {per_fold[0]:.3f} / {per_fold[1]:.3f}" in (run / "table.md").read_text()
    model, info = load_checkpoint(run / "fused-multi" / "model.ckpt")
    assert info.config.fusion == "late"
    assert float(model.fusion_weight) == pytest.approx(overall, abs=1e-6)
    # classification-only fused models have one head to fuse: they concatenate
    _, cls_info = load_checkpoint(run / "fused-cls" / "model.ckpt")
    assert cls_info.config.fusion == "concat"
    # the served volume is the weighed mix of the heads
    model.eval()
    with torch.no_grad():
        out = model(torch.zeros(2, 3, 16, 16), torch.randn(2, info.config.tactile_inputs))
    w = float(model.fusion_weight)
    mixed = out["volume_touch"] + w * (out["volume_image"] - out["volume_touch"])
    torch.testing.assert_close(out["volume"], mixed)
    # resuming the finished run reads the fused folds back and fuses them the same way
    assert main([*argv, "--modality", "fused", "--task", "all", "--seed", "5"]) == 0
    again = json.loads((run / "metrics.json").read_text())["fusion_weights"]
    assert again == weights


def test_the_late_fusion_weight_minimises_the_mean_absolute_error_of_the_mix() -> None:
    import numpy as np

    from training.held_out import late_fusion_weight

    rng = np.random.default_rng(0)
    touch, image = rng.normal(0, 1.0, 4000), rng.normal(0, 3.0, 4000)
    w = late_fusion_weight(touch, image)
    assert 0.03 < w < 0.2  # the image earns a little: its errors are 3x and independent
    grid = np.linspace(0, 1, 2001)
    mae = [np.abs((1 - g) * touch + g * image).mean() for g in grid]
    assert np.abs((1 - w) * touch + w * image).mean() <= min(mae) + 1e-9  # the exact minimum
    heavy = rng.standard_t(2, 4000)  # heavy-tailed touch errors: squares would weigh the tail
    assert (
        np.abs((1 - (m := late_fusion_weight(heavy, image))) * heavy + m * image).mean()
        <= min(np.abs((1 - g) * heavy + g * image).mean() for g in grid) + 1e-9
    )
    centred = touch - np.median(touch)
    assert late_fusion_weight(centred, centred + 5.0) <= 1e-3  # a biased copy adds nothing
    assert late_fusion_weight(image, touch) == pytest.approx(1 - w, abs=1e-3)
    assert late_fusion_weight(touch, touch) == 0.0
    assert late_fusion_weight([], []) == 0.0


def test_fold_seed_keeps_the_folds_of_one_seed_under_another_training_seed(
    tiny_dataset: Path, tiny_preset: Path, tmp_path: Path
) -> None:
    def run(name: str, *seeds: str) -> Path:
        out = tmp_path / name
        argv = [str(tiny_dataset), "--out", str(out), "--preset", str(tiny_preset), "--folds", "2"]
        argv += ["--modality", "tactile", "--task", "reg", "--no-final", *seeds]
        assert main(argv) == 0
        return out

    def test_trials(out: Path) -> list[list[str]]:
        return [
            json.loads((out / "tactile-reg" / f"fold{k}" / "metrics.json").read_text())[
                "test_trials"
            ]
            for k in (0, 1)
        ]

    plain, other = run("s3", "--seed", "3"), run("s5f3", "--seed", "5", "--fold-seed", "3")
    assert test_trials(other) == test_trials(plain)
    assert test_trials(run("s5", "--seed", "5")) != test_trials(plain)  # the option matters
    assert json.loads((other / "run.json").read_text())["config"]["fold_seed"] == 3
    assert "fold_seed" not in json.loads((plain / "run.json").read_text())["config"]
    assert "seed 5 (folds: seed 3)" in (other / "table.md").read_text()
