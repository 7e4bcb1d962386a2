"""Reference estimators recover known laws without seeing held-out trials; split-conformal
half-widths and their leave-one-fold-out coverage."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from schemas.errors import ConfigError
from tests.support.training import write_dataset
from tests.training.tiny import tiny_preset
from training import reference
from training.checkpoint import load_checkpoint
from training.data import load_dataset
from training.ddp import DistContext
from training.experiment import run_experiment
from training.folds import Fold, grouped_folds, make_folds
from training.held_out import held_out_rows
from training.metrics import FoldMetrics, conformal_quantile, interval_check
from training.model import MODALITIES
from training.plan import ExperimentPlan
from training.reference import (
    Design,
    PenaltySearch,
    choose_alpha,
    cross_validate,
    fit_reference,
    image_features,
    run_image_reference,
)
from training.table import table_json, table_markdown


def _trials(
    n_trials: int, frames: int, dim: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Features that vary per trial and jitter per frame; trial ids; an ``n_trials`` layout."""
    rng = np.random.default_rng(seed)
    centre = rng.uniform(-1.0, 1.0, size=(n_trials, dim))
    x = np.repeat(centre, frames, axis=0) + rng.normal(0, 0.05, size=(n_trials * frames, dim))
    ids = np.repeat([f"t{i:03d}" for i in range(n_trials)], frames).astype(object)
    return x, ids, rng.normal(0, 1, size=n_trials * frames)


def _folds(ids: np.ndarray, y: np.ndarray, k: int = 3) -> tuple[list[Fold], list[np.ndarray]]:
    folds = grouped_folds(ids, y, k=k, seed=0)
    return folds, [f.test for f in folds]


def test_ridge_recovers_a_linear_law() -> None:
    x, ids, noise = _trials(40, 6, 5, seed=1)
    coef = np.array([12.0, -7.0, 3.0, 0.0, 20.0])
    y = 70.0 + x @ coef + 0.5 * noise
    folds, tests = _folds(ids, y)
    result = cross_validate("ridge", x, y, ids, folds, tests)
    assert max(f.mae_ml for f in result.folds) < 1.0, [f.mae_ml for f in result.folds]
    # the fitted weights, back on the features' scale, are the law's
    model = result.models[0]
    slope = model.weights / model.design.col_std / model.design.std
    assert np.allclose(slope, coef, atol=0.3)
    assert all(f.n_test == len(t) for f, t in zip(result.folds, tests, strict=True))


def test_poly2_recovers_a_quadratic_law_that_a_linear_ridge_cannot() -> None:
    x, ids, noise = _trials(60, 5, 4, seed=2)
    y = 60.0 + 30.0 * x[:, 0] * x[:, 1] + 25.0 * x[:, 2] ** 2 - 10.0 * x[:, 3] + 0.3 * noise
    folds, tests = _folds(ids, y)
    quad = cross_validate("poly2-ridge", x, y, ids, folds, tests)
    lin = cross_validate("ridge", x, y, ids, folds, tests)
    quad_mae = np.mean([f.mae_ml for f in quad.folds])
    lin_mae = np.mean([f.mae_ml for f in lin.folds])
    assert quad_mae < 1.0 and lin_mae > 5.0, (quad_mae, lin_mae)
    # 4 linear terms, 10 products and squares
    assert quad.models[0].design.n_columns == 4 + 10


def test_predictions_are_clipped_to_the_volume_range() -> None:
    x, ids, _ = _trials(12, 4, 2, seed=3)
    y = 75.0 + 200.0 * x[:, 0]  # far outside [0, 150] at the ends
    model, _ = fit_reference("ridge", x, y, ids, PenaltySearch(max_volume_ml=150.0))
    pred = model.predict(x)
    assert pred.min() == 0.0 and pred.max() == 150.0


def test_the_penalty_search_follows_the_noise() -> None:
    """Many noisy features and a weak signal need a large penalty; a clean law a small one
    (so the search is not a constant)."""
    rng = np.random.default_rng(4)
    ids = np.repeat([f"t{i}" for i in range(15)], 2).astype(object)
    x = rng.normal(size=(30, 20))
    noisy = 50.0 + x[:, 0] + rng.normal(0, 20.0, 30)
    clean = 50.0 + 10.0 * x[:, 0] + rng.normal(0, 0.01, 30)
    alpha_noisy, _ = choose_alpha("ridge", x, noisy, ids)
    alpha_clean, inner = choose_alpha("ridge", x, clean, ids)
    assert alpha_noisy >= 100.0 * alpha_clean, (alpha_noisy, alpha_clean)
    assert len(inner) == len(reference.ALPHAS) and np.isfinite(inner).all()


def test_the_penalty_search_and_the_fit_never_see_held_out_trials(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    x, ids, noise = _trials(30, 4, 3, seed=5)
    y = 40.0 + x @ np.array([5.0, 1.0, -3.0]) + 2.0 * noise
    folds, tests = _folds(ids, y)
    seen: list[set[str]] = []
    real = reference.choose_alpha

    def spy(
        kind: str, x_: np.ndarray, y_: np.ndarray, groups: np.ndarray, *search: PenaltySearch
    ) -> object:
        seen.append(set(groups.tolist()))
        return real(kind, x_, y_, groups, *search)

    monkeypatch.setattr(reference, "choose_alpha", spy)
    clean = cross_validate("poly2-ridge", x, y, ids, folds, tests)
    assert len(seen) == len(folds)
    for fold, groups in zip(folds, seen, strict=True):
        assert groups == set(ids[fold.train]) and groups.isdisjoint(ids[fold.test])

    # poison every fold's held-out rows in turn: NaN volumes, absurd features; what that fold
    # chose and fitted is unchanged (any use of them would turn it into NaN or move it)
    for fold in folds:
        xp, yp = x.copy(), y.copy()
        xp[fold.test] = 1e6
        yp[fold.test] = np.nan
        poisoned = cross_validate("poly2-ridge", xp, yp, ids, folds, tests)
        k = fold.index
        assert poisoned.alphas[k] == clean.alphas[k]
        assert np.array_equal(poisoned.models[k].weights, clean.models[k].weights)
        assert np.array_equal(poisoned.models[k].design.mean, clean.models[k].design.mean)


def test_the_design_is_standardised_on_its_own_rows_and_constant_features_stay_finite() -> None:
    rng = np.random.default_rng(6)
    x = np.c_[rng.normal(5.0, 3.0, size=(50, 2)), np.full(50, 10.0)]  # a constant grip force
    design = Design.fit("poly2-ridge", x)
    cols = design.transform(x)
    assert np.isfinite(cols).all() and cols.shape == (50, 3 + 6)
    live = cols.std(axis=0) > 0
    assert np.allclose(cols.mean(axis=0), 0.0, atol=1e-9)
    assert np.allclose(cols.std(axis=0)[live], 1.0) and live.sum() == 5  # x0, x1, x0x0, x0x1, x1x1


def test_an_unknown_reference_is_refused() -> None:
    with pytest.raises(ValueError, match="reference 'cubic'"):
        Design.fit("cubic", np.zeros((3, 2)))


# -- split-conformal intervals -----------------------------------------------------------------


def test_the_conformal_quantile_is_the_ceil_n_plus_1_rank() -> None:
    errors = np.array([3.0, -1.0, 10.0, 2.0, 7.0, -5.0, 4.0, 9.0, 6.0, 8.0])  # |.| = 1..10
    assert conformal_quantile(errors, 0.9) == 10.0  # ceil(11 * 0.9) = 10th smallest
    assert conformal_quantile(errors, 0.8) == 9.0  # ceil(8.8) = 9
    assert conformal_quantile(errors, 0.5) == 6.0  # ceil(5.5) = 6
    assert conformal_quantile(errors[:5], 0.9) == math.inf  # ceil(5.4) = 6 > 5
    assert conformal_quantile(np.arange(1.0, 20.0), 0.9) == 18.0  # ceil(18) = 18
    with pytest.raises(ValueError, match="level"):
        conformal_quantile(errors, 1.0)
    with pytest.raises(ValueError, match="no errors"):
        conformal_quantile(np.zeros(0), 0.9)


def test_coverage_is_measured_on_the_fold_left_out_of_the_quantile() -> None:
    # fold 0's errors are small, fold 1's large: each is checked against the other's quantile
    small = np.linspace(0.1, 1.0, 10)
    large = np.linspace(1.0, 10.0, 10)
    ids = [np.repeat(["a", "b"], 5).astype(object), np.repeat(["c", "d"], 5).astype(object)]
    check = interval_check([small, large], ids, level=0.9)
    assert check.half_width_per_fold_ml == [10.0, 1.0]
    assert check.coverage_per_fold == [1.0, 0.1]  # of fold 1, only the 1.0 is inside
    assert check.trial_coverage_per_fold == [1.0, pytest.approx(0.1)]  # trial c 1/5, d 0/5
    assert check.coverage_mean == pytest.approx(0.55)
    # the all-fold half-width pools every frame: ceil(21 * 0.9) = 19th of 20
    assert check.half_width_ml == np.sort(np.r_[small, large])[18]
    assert check.n_frames == 20 and check.n_trials == 4
    record = check.to_dict()
    assert record["coverage_mean"] == pytest.approx(0.55) and record["level"] == 0.9


def test_exchangeable_errors_are_covered_at_the_level() -> None:
    rng = np.random.default_rng(7)
    errors = [np.abs(rng.normal(0, 5.0, 400)) for _ in range(3)]
    check = interval_check(errors, level=0.9)
    assert all(0.85 <= c <= 0.95 for c in check.coverage_per_fold), check.coverage_per_fold
    assert check.n_trials == 0


# -- in a vt-train run ---------------------------------------------------------------------------


def _plan(dataset: Path, out: Path, **changes: object) -> ExperimentPlan:
    preset = tiny_preset(
        epochs=3,
        batch_size=8,
        eval_frames_per_trial=4,
        tactile_branch="fc",  # the paper's branch: no ridge warm start, a quicker test
        grip_force_input=False,
    )
    plan = ExperimentPlan(
        dataset=dataset,
        out=out,
        preset=preset,
        modalities=("tactile",),
        tasks=("reg",),
        folds=3,
        split="grouped",
        seed=3,
        device=torch.device("cpu"),
        pretrained=None,
        num_workers=0,
        show_progress=False,
        threads=1,
        tactile_inputs=("raw",),
    )
    return replace(plan, **changes)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(
        tmp_path_factory.mktemp("ref") / "ds", n_trials=9, pairs_per_trial=6, image_size=24
    )


def _errors(vdir: Path, k: int) -> np.ndarray:
    with np.load(vdir / f"fold{k}" / "predictions.npz") as z:
        return np.abs(z["pred_ml"] - z["true_ml"])


@pytest.mark.slow
def test_a_run_scores_references_and_intervals_on_the_learned_models_frames(
    tiny: Path, tmp_path: Path
) -> None:
    plan = _plan(tiny, tmp_path / "run")
    run_experiment(plan, DistContext())
    data = load_dataset(tiny)
    folds = make_folds("grouped", data.pairs.trial_id, data.pairs.volume_ml, k=3, seed=3)
    vdir = plan.out / "tactile-reg"
    metrics = json.loads((plan.out / "metrics.json").read_text())
    learned = metrics["rows"]["regression"]["tactile"]
    assert metrics["tactile_inputs"] == ["raw"] and learned["variant"] == "tactile-reg"
    for name in ("ridge", "poly2-ridge"):
        ref = metrics["references"][name]["raw"]
        assert ref["folds"] == 3 and ref["features"][-1] == "grip_force_n"
        assert len(ref["alpha_per_fold"]) == 3
        for k, fold in enumerate(folds):
            # the same held-out frames as the learned model: 4 spaced frames of each trial
            with np.load(vdir / f"fold{k}" / "predictions.npz") as z:
                rows = z["rows"]
                assert np.array_equal(rows, held_out_rows(data, fold, 4))
                assert len(rows) == 4 * len(set(data.pairs.trial_id[fold.test]))
                assert learned["per_fold"][k]["mae_ml"] == pytest.approx(
                    float(np.abs(z["pred_ml"] - z["true_ml"]).mean())
                )
            assert ref["per_fold"][k]["n_test"] == len(rows)
    # the factory's skin responds linearly to the volume: the linear reference nails it
    assert metrics["references"]["ridge"]["raw"]["mae_ml_mean"] < 3.0
    # the all-data model carries the half-width of every fold's held-out errors
    errors = [_errors(vdir, k) for k in range(3)]
    _, info = load_checkpoint(vdir / "model.ckpt")
    assert info.interval_ml == pytest.approx(conformal_quantile(np.concatenate(errors), 0.9))
    assert info.interval_level == 0.9
    check = metrics["intervals"]["tactile-reg"]
    assert check["coverage_per_fold"] == interval_check(errors).coverage_per_fold
    assert check["half_width_ml"] == pytest.approx(info.interval_ml)
    table = (plan.out / "table.md").read_text()
    assert "Tactile input `raw`" in table and "+ the grip force" in table
    assert "| ridge | " in table and "| poly2-ridge | " in table
    assert "| tactile-reg | " in table and "| reference ridge (raw) | " in table

    # a rerun reads the folds' predictions back and computes the same interval
    (plan.out / "metrics.json").unlink()
    before = (vdir / "fold0" / "predictions.npz").stat().st_mtime_ns
    run_experiment(plan, DistContext())
    again = json.loads((plan.out / "metrics.json").read_text())
    assert again["intervals"]["tactile-reg"] == check
    assert (vdir / "fold0" / "predictions.npz").stat().st_mtime_ns == before
    # a fold finished without recorded predictions: no interval, said so in the table
    (vdir / "fold1" / "predictions.npz").unlink()
    run_experiment(plan, DistContext())
    assert json.loads((plan.out / "metrics.json").read_text())["intervals"]["tactile-reg"] is None
    assert "no held-out predictions recorded" in (plan.out / "table.md").read_text()


def test_an_unknown_or_repeated_tactile_input_is_refused(tiny: Path, tmp_path: Path) -> None:
    for inputs in (("wet",), ("raw", "raw"), ()):
        with pytest.raises(ConfigError, match="tactile inputs"):
            run_experiment(_plan(tiny, tmp_path / "x", tactile_inputs=inputs), DistContext())
    assert not (tmp_path / "x").exists()


def test_a_second_tactile_input_gets_its_own_columns_and_variant_names() -> None:
    plan = _plan(Path("ds"), Path("run"), modalities=MODALITIES, tactile_inputs=("tared", "raw"))
    names = [v.name for v in plan.variants()]
    assert names[:3] == ["vision-reg", "tactile-reg", "fused-reg"]
    assert names[3:] == ["tactile-reg-raw", "fused-reg-raw"]  # vision reads no skin: once
    assert [v.tactile_input for v in plan.variants()] == ["tared"] * 3 + ["raw"] * 2
    assert plan.config_record()["tactile_inputs"] == ["tared", "raw"]
    assert "tactile_inputs" not in replace(plan, tactile_inputs=("raw",)).config_record()

    def folds(mae: float) -> list[FoldMetrics]:
        return [FoldMetrics(k, mae + k, mae + k, None, 8, 2) for k in range(3)]

    results = {n: folds(float(i + 1)) for i, n in enumerate(names)}
    refs = {"tared": {"ridge": folds(20.0)}, "raw": {"ridge": folds(30.0)}}
    text = table_markdown(
        results, caption="c", inputs=("tared", "raw"), references=refs, reference_caption="r"
    )
    lines = text.splitlines()
    assert lines[2] == "| task \\ input | vision | tactile | fused | tactile (raw) | fused (raw) |"
    assert (
        lines[5]
        == "| regression | 2.00 ± 0.58 | 3.00 ± 0.58 | 4.00 ± 0.58 | 5.00 ± 0.58 | 6.00 ± 0.58 |"
    )
    assert "| reference | input | MAE (ml) |" in lines
    assert "| ridge | tared | 21.00 ± 0.58 |" in lines and "| ridge | raw | 31.00 ± 0.58 |" in lines
    record = table_json(results, inputs=("tared", "raw"), references=refs)
    row = record["rows"]["regression"]
    assert list(row) == ["vision", "tactile", "fused", "tactile-raw", "fused-raw"]
    assert row["fused-raw"]["variant"] == "fused-reg-raw"
    assert record["references"]["ridge"]["raw"]["variant"] == "reference-ridge-raw"
    # a run of one input keeps the layout of before: three columns, plain names
    plain = table_json({"tactile-reg": folds(1.0)})
    assert set(plain) == {"metric", "rows"}
    assert set(plain["rows"]["regression"]["tactile"]) == {
        "variant",
        "mae_ml_mean",
        "mae_ml_se",
        "folds",
        "per_fold",
    }


def test_the_image_reference_reads_the_liquid_column_from_a_thumbnail(tmp_path: Path) -> None:
    data = load_dataset(
        write_dataset(tmp_path / "ds", n_trials=12, pairs_per_trial=3, image_size=64, seed=2)
    )
    x = image_features(data)
    assert x.shape == (36, 192) and x.min() >= 0 and x.max() <= 255
    folds = make_folds("grouped", data.pairs.trial_id, data.pairs.volume_ml, k=3, seed=0)
    result = run_image_reference(data, folds, [f.test for f in folds])
    mae = np.mean([f.mae_ml for f in result.folds])
    spread = np.abs(data.pairs.volume_ml - data.pairs.volume_ml.mean()).mean()
    assert result.name == "image-ridge" and result.tactile_input == "image"
    assert mae < 0.3 * spread, (mae, spread)  # far better than predicting the mean


def test_the_references_run_numpys_blas_on_one_thread_and_restore_it() -> None:
    blas = reference._numpy_openblas()
    if blas is None:
        pytest.skip("numpy's BLAS here is not its bundled OpenBLAS")
    blas.set(2)
    with reference.one_blas_thread():
        assert blas.get() == 1
        with reference.one_blas_thread():  # nested: still one, and the outer level survives
            assert blas.get() == 1
        assert blas.get() == 1
    assert blas.get() == 2
    seen: list[int] = []
    real = reference._Solution.of

    def spy(design: object, x: np.ndarray, y: np.ndarray) -> object:
        seen.append(int(blas.get()))
        return real(design, x, y)  # type: ignore[arg-type]

    x, ids, noise = _trials(9, 3, 2, seed=8)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(reference._Solution, "of", staticmethod(spy))
        fit_reference("ridge", x, x[:, 0] + noise, ids)
    assert seen and set(seen) == {1} and blas.get() == 2
