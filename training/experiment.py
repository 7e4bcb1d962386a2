"""A whole ``vt-train`` run: every variant, K-fold cross-validation, final models, tables.

Layout of RUN/::

    run.json                  exact config, preset and its differences from the paper, dataset
                              manifest sha256, software versions, seed, devices
    table.md, metrics.json    Table 1 analog (mean +/- standard error over folds)
    <variant>/fold<k>/metrics.json   one held-out fold (and its per-epoch history)
    <variant>/fold<k>/predictions.npz   its held-out frames: rows, trial ids, predicted and
                              true volumes (what the interval of the all-data model is made of);
                              a late-fused model's also each head's volume and the weight
    <variant>/fold<k>/last.pt        while a fold trains: the resumable state
    <variant>/final/metrics.json     the all-data model's history
    <variant>/model.ckpt      the all-data model (training.checkpoint)
    <variant>/curves.png      training curves

A rerun of the same command on the same RUN resumes: finished folds are read back, an
unfinished one continues from its ``last.pt``; :mod:`training.run_folder` says what a RUN
holding another run gets (``run.json``'s ``status``, the lock, ``RUN.failed-N``).

Every run also cross-validates the closed-form reference estimators of
:mod:`training.reference` on the same folds and held-out frames, and turns each variant's
held-out errors into a split-conformal interval (:func:`training.metrics.interval_check`);
:mod:`training.run_tables` writes the tables.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from schemas.errors import ConfigError, DiskFullError
from schemas.tactile import N_CHANNELS
from training.calibration import calibration_images
from training.checkpoint import ModelInfo, load_checkpoint, read_checkpoint, save_checkpoint
from training.compose import compose_variant
from training.curves import plot_curves
from training.data import LoadedDataset, load_dataset, tactile_inputs, with_train_only
from training.ddp import DistContext
from training.folds import Fold, add_to_training, make_folds
from training.held_out import (
    PREDICTIONS,
    FoldResult,
    HeldOut,
    VariantResult,
    fold_record,
    fuse_fold,
    held_out_rows,
    late_weights,
    read_fold_metrics,
    variant_interval,
)
from training.jsonfile import write_json
from training.metrics import FoldMetrics, IntervalCheck
from training.model import ModelConfig
from training.novelty import Novelty
from training.plan import ExperimentPlan, Variant
from training.preprocess import TACTILE_INPUTS, normalise_tactile
from training.progress import JobProgress, model_kind
from training.reference import ReferenceResult
from training.run_folder import (
    RUN_RECORD,
    extend_plan,
    mark_ended,
    prepare_run_dir,
    read_run_record,
    unlock_run,
    written_name,
)
from training.run_tables import cross_validate_references, print_references, write_tables
from training.train import FitSpec, fit, predict_rows


def _run_variant(
    plan: ExperimentPlan,
    data: LoadedDataset,
    ctx: DistContext,
    variant: Variant,
    folds: list[Fold],
    signature_base: dict[str, Any],
    job: JobProgress,
) -> VariantResult:
    vdir = plan.out / variant.name
    config = (
        ModelConfig(
            modality=variant.modality,
            task=variant.task,
            n_classes=data.manifest.n_classes,
            tactile_branch=plan.preset.tactile_branch,  # type: ignore[arg-type]
            # a tactile-only model has no image branch: its config keeps the default
            backbone=plan.preset.backbone if variant.modality != "tactile" else "resnet34",
            tactile_inputs=N_CHANNELS + 1 if plan.preset.grip_force_input else N_CHANNELS,
            # late fusion weighs two regression heads: a fused model that has one
            fusion=plan.preset.fusion  # type: ignore[arg-type]
            if variant.modality == "fused" and variant.task != "cls"
            else "concat",
        )
        if plan.finetune is None
        else plan.finetune.config()
    )
    spec = FitSpec(
        variant=variant.name,
        config=config,
        parent=plan.finetune,
        preset=plan.preset,
        seed=plan.seed,
        device=plan.device,
        autocast=plan.autocast,
        pretrained=plan.pretrained,
        num_workers=plan.num_workers,
        show_progress=plan.show_progress,
        tactile_input=variant.tactile_input,
    )
    result = VariantResult()
    histories: dict[str, list[dict[str, Any]]] = {}
    for fold in folds:
        done = _run_fold(plan, data, ctx, spec, fold, vdir, signature_base, job)
        _model_done(plan, ctx, job)
        result.folds.append(done)
        histories[f"fold {fold.index + 1}"] = done.history  # numbered as the console numbers it
    if spec.config.fusion == "late":
        result.fusion_weight = _fuse_folds(plan, data, ctx, result, vdir, folds)
    result.interval = variant_interval(result)
    if plan.final_models:
        histories["final"] = _final_model(
            plan,
            data,
            ctx,
            spec,
            vdir,
            signature_base,
            job,
            result.interval,
            fusion_weight=result.fusion_weight,
            folds=folds,
        )
        _model_done(plan, ctx, job)
    if ctx.is_main:
        try:
            plot_curves(vdir / "curves.png", variant.name, histories)
        except OSError as exc:  # a failed write names no file (or a temporary one)
            raise OSError(exc.errno, exc.strerror, str(vdir / "curves.png")) from None
    return result


def _fuse_folds(
    plan: ExperimentPlan,
    data: LoadedDataset,
    ctx: DistContext,
    result: VariantResult,
    vdir: Path,
    folds: list[Fold],
) -> float:
    """A late-fused variant's folds, once all are trained: each fold's volumes made of its two
    heads with the weight chosen on the other folds (:func:`training.held_out.late_weights`),
    its predictions and metrics rewritten with them; returns the weight over all folds (the
    all-data model's). A fold whose heads were not recorded keeps its touch-only volumes and
    leaves the all-data model at weight 0."""
    held = [f.held_out for f in result.folds]
    if any(h is None or h.heads_ml is None for h in held):
        return 0.0
    complete = [h for h in held if h is not None]
    per_fold, overall = late_weights(complete)
    for done, h, weight, fold in zip(result.folds, complete, per_fold, folds, strict=True):
        fused, done.metrics = fuse_fold(
            h, weight, done.metrics, max_volume_ml=data.manifest.max_volume_ml
        )
        done.held_out = fused
        if ctx.is_main:
            fdir = vdir / f"fold{fold.index}"
            fused.save(fdir / PREDICTIONS)
            raw = json.loads((fdir / "metrics.json").read_text(encoding="utf-8"))
            raw["metrics"] = done.metrics.to_dict()
            raw["fusion_weight"] = weight
            write_json(fdir / "metrics.json", raw)
    ctx.barrier()
    return overall


def _run_fold(
    plan: ExperimentPlan,
    data: LoadedDataset,
    ctx: DistContext,
    spec: FitSpec,
    fold: Fold,
    vdir: Path,
    signature_base: dict[str, Any],
    job: JobProgress,
) -> FoldResult:
    """One cross-validation fold: read back if finished, else train (resuming) and evaluate."""
    fdir = vdir / f"fold{fold.index}"
    done = read_fold_metrics(fdir / "metrics.json")
    if done is not None:
        job.skip(model_kind(spec.config.modality), plan.preset.epochs)
        return FoldResult(*done, held_out=HeldOut.load(fdir / PREDICTIONS))
    if ctx.is_main:
        fdir.mkdir(parents=True, exist_ok=True)
    ctx.barrier()
    signature = json.dumps(
        {**signature_base, "variant": spec.variant, "fold": fold.index}, sort_keys=True
    )
    model, info, history = fit(
        data,
        fold.train,
        fold.test,
        spec=spec,
        label=f"{spec.variant} fold {fold.index + 1}/{plan.folds}",
        ctx=ctx,
        state_path=fdir / "last.pt",
        signature=signature,
        job=job,
    )
    rows = held_out_rows(data, fold, plan.preset.eval_frames_per_trial)
    heads: dict[str, np.ndarray] = {}
    pred, correct = predict_rows(
        model,
        info,
        data,
        rows,
        ctx=ctx,
        batch_size=plan.preset.batch_size,
        num_workers=plan.num_workers,
        heads=heads,
    )
    # a late-fused fold is scored at weight 0 (touch) until all folds are in (_fuse_folds)
    held = HeldOut(rows, data.pairs.trial_id[rows], pred, data.pairs.volume_ml[rows], heads or None)
    metrics = fold_record(held, spec.config.has_cls, correct, fold.index)
    test_trials = sorted(set(data.pairs.trial_id[fold.test].tolist()))
    if ctx.is_main:
        held.save(fdir / PREDICTIONS)  # before metrics.json, which marks the fold done
        record = {"metrics": metrics.to_dict(), "history": history, "test_trials": test_trials}
        write_json(fdir / "metrics.json", record)
        (fdir / "last.pt").unlink(missing_ok=True)
    ctx.barrier()
    return FoldResult(metrics, history, held)


def _final_model(
    plan: ExperimentPlan,
    data: LoadedDataset,
    ctx: DistContext,
    spec: FitSpec,
    vdir: Path,
    signature_base: dict[str, Any],
    job: JobProgress,
    interval: IntervalCheck | None = None,
    *,
    fusion_weight: float | None = None,
    folds: Sequence[Fold] = (),
) -> list[dict[str, Any]]:
    """The variant trained on all data, saved as ``<variant>/model.ckpt`` with the
    cross-validated interval's half-width (``interval_ml``, None when it is not finite or
    not known) and, late-fused, the image head's weight chosen on all folds' held-out frames."""
    fdir = vdir / "final"
    ckpt = vdir / "model.ckpt"
    done = read_fold_metrics(fdir / "metrics.json")
    if done is not None and ckpt.exists():
        # a damaged checkpoint raises rather than being reported as done
        info, _, calibration = read_checkpoint(ckpt)
        if ctx.is_main and calibration is None and info.config.uses_image:
            _add_calibration(ckpt, data)
        ctx.barrier()
        job.skip(model_kind(spec.config.modality), plan.preset.epochs)
        return done[1]
    if ctx.is_main:
        fdir.mkdir(parents=True, exist_ok=True)
    ctx.barrier()
    signature = json.dumps(
        {**signature_base, "variant": spec.variant, "fold": "final"}, sort_keys=True
    )
    all_rows = np.arange(len(data.pairs))
    model, info, history = fit(
        data,
        all_rows,
        None,
        spec=spec,
        label=f"{spec.variant} final",
        ctx=ctx,
        state_path=fdir / "last.pt",
        signature=signature,
        job=job,
    )
    if interval is not None and math.isfinite(interval.half_width_ml):
        info.interval_ml = float(interval.half_width_ml)
        info.interval_level = float(interval.level)
    if fusion_weight is not None and spec.config.fusion == "late":
        model.fusion_weight.fill_(fusion_weight)
    describe_inputs(info, data, folds)
    if ctx.is_main:
        save_checkpoint(ckpt, model, info, calibration=calibration_images(data, all_rows, info))
        last = history[-1] if history else {}
        metrics = FoldMetrics(
            fold=-1,
            mae_ml=float(last.get("train_mae_ml") or float("nan")),
            rmse_ml=float("nan"),
            accuracy=None,
            n_test=0,
            n_test_trials=0,
        )
        record = {
            "metrics": metrics.to_dict(),
            "history": history,
            "model_id": info.model_id,
            "interval_ml": info.interval_ml,
            "interval_level": info.interval_level,
            **({"fusion_weight": fusion_weight} if spec.config.fusion == "late" else {}),
        }
        write_json(fdir / "metrics.json", record)
        (fdir / "last.pt").unlink(missing_ok=True)
    ctx.barrier()
    return history


def _add_calibration(ckpt: Path, data: LoadedDataset) -> None:
    """A finished all-data image model saved before checkpoints carried calibration images
    gains them, from the rows it was trained on (every row of ``data``), as training stores them
    now; its weights and model id stay as they were (the file is replaced atomically)."""
    model, info = load_checkpoint(ckpt)
    images = calibration_images(data, np.arange(len(data.pairs)), info)
    save_checkpoint(ckpt, model, info, calibration=images)
    n = 0 if images is None else images.shape[0]
    print(f"{ckpt}: added its {n} calibration images (weights unchanged)", file=sys.stderr)


def job_progress(plan: ExperimentPlan, n_folds: int) -> JobProgress:
    """The epochs of the whole run: every trained variant x fold, plus its final model (a
    composed one trains nothing)."""
    per_variant = n_folds + (1 if plan.final_models else 0)
    trained = [v for v in plan.variants() if not plan.composed(v)]
    return JobProgress(
        [(model_kind(v.modality), plan.preset.epochs) for v in trained] * per_variant
    )


def _model_done(plan: ExperimentPlan, ctx: DistContext, job: JobProgress) -> None:
    if job.model_done() and plan.show_progress and ctx.is_main:
        print(job.line(), file=sys.stderr, flush=True)


def _cpu_times() -> tuple[int, int]:
    """(busy, total) jiffies of all CPUs from /proc/stat (Linux)."""
    with open("/proc/stat", encoding="ascii") as f:
        values = [int(v) for v in f.readline().split()[1:]]
    idle = values[3] + (values[4] if len(values) > 4 else 0)  # idle + iowait
    return sum(values) - idle, sum(values)


def busy_cores(window_s: float = 0.5) -> float:
    """Cores' worth of CPU other processes use right now (sampled over ``window_s``, while this
    one waits); the 1-minute load average where /proc/stat is missing."""
    try:
        busy0, total0 = _cpu_times()
        time.sleep(window_s)
        busy1, total1 = _cpu_times()
    except (OSError, ValueError, IndexError):
        try:
            return os.getloadavg()[0]
        except OSError:
            return 0.0
    cores = os.cpu_count() or 1
    return cores * (busy1 - busy0) / max(total1 - total0, 1)


def _choose_threads(plan: ExperimentPlan) -> int:
    """torch's intra-op threads for this run: ``--threads``, else the count a run being
    resumed used (results depend on it), else the cores that other work leaves idle.

    Two threads on two cores that other processes also use wait on each other whenever one is
    descheduled: a ResNet step then takes 3-30x longer, while one thread degrades gracefully
    (docs/training.md). So with B cores' worth of other work running (:func:`busy_cores`,
    sampled now rather than the lagging load average, which still counts the labeler that ran
    a moment ago) on N cores we take ``max(1, N - round(B))``, once, and record it; the count
    stays fixed for the whole run.
    """
    if plan.threads is not None:
        return plan.threads
    old = read_run_record(plan.out / RUN_RECORD)
    try:
        if old is not None:
            return max(1, int(old["torch_threads"]))
    except (ValueError, KeyError, TypeError, OverflowError):
        pass
    return max(1, torch.get_num_threads() - round(busy_cores()))


def _check_inputs(plan: ExperimentPlan) -> None:
    inputs = plan.tactile_inputs
    bad = [i for i in inputs if i not in TACTILE_INPUTS]
    if not inputs or bad or len(set(inputs)) != len(inputs):
        raise ConfigError(
            f"tactile inputs {list(inputs)}: give one or more different ones of "
            f"{', '.join(TACTILE_INPUTS)}"
        )


def run_experiment(plan: ExperimentPlan, ctx: DistContext) -> dict[str, list[FoldMetrics]]:
    """Run every variant of ``plan``; returns per-variant fold metrics and writes RUN/."""
    t0 = time.perf_counter()
    _check_inputs(plan)
    # bad input fails before anything else happens
    data = with_train_only(load_dataset(plan.dataset), plan.train_also)
    if plan.finetune is not None:
        plan.finetune.check_dataset(data)
    plan = extend_plan(plan, data)
    new = [n for n in plan.asked_names() if n not in {v.name for v in plan.earlier}]
    if plan.earlier and new and plan.show_progress and ctx.is_main:
        print(
            f"vt-train: adding {', '.join(new)} to the run in {plan.out} (it holds "
            f"{', '.join(v.name for v in plan.earlier)})",
            file=sys.stderr,
        )
    n = data.n_eval_rows  # the folds split the evaluated rows; the train-only ones follow
    folds = make_folds(
        plan.split,
        data.pairs.trial_id[:n],
        data.pairs.volume_ml[:n],
        k=plan.folds,
        seed=plan.split_seed,
    )
    folds = add_to_training(folds, np.arange(n, len(data.pairs)))
    # the references cost a second and fail early on a dataset their input cannot be made of
    refs = cross_validate_references(plan, data, folds)
    torch.set_num_threads(_choose_threads(plan))
    # OpenCV's own thread pool would fight torch's threads for the cores while this process
    # decodes (0 loader workers) or shares them with workers; measured in bench_training.py
    cv2.setNumThreads(1)
    record = prepare_run_dir(plan, data, ctx)
    try:
        results = _run_all(plan, data, ctx, folds, refs, record)
        if ctx.is_main:
            record["status"] = "finished"
            record["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            record["seconds_this_invocation"] = time.perf_counter() - t0
            write_json(plan.out / RUN_RECORD, record)
    except KeyboardInterrupt:
        if ctx.is_main:
            mark_ended(plan, record, "interrupted", "interrupted by Ctrl-C")
        raise
    except OSError as exc:
        # A write failed (a full disk): what was written stays, the run is marked failed and
        # the same command resumes it once there is room.
        where = written_name(exc.filename) or str(plan.out)
        message = f"{where}: cannot write ({exc.strerror or exc})"
        if ctx.is_main:
            mark_ended(plan, record, "failed", message)
        raise DiskFullError(
            f"{message}; the run is marked failed, run the same command again once there is "
            "room (it resumes)"
        ) from None
    except BaseException as exc:
        if ctx.is_main:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            mark_ended(plan, record, "failed", f"{type(exc).__name__}: {first}")
        raise
    finally:
        unlock_run(plan.out)
    ctx.barrier()
    return {name: r.metrics for name, r in results.items()}


def _run_all(
    plan: ExperimentPlan,
    data: LoadedDataset,
    ctx: DistContext,
    folds: list[Fold],
    refs: dict[str, dict[str, ReferenceResult]],
    record: dict[str, Any],
) -> dict[str, VariantResult]:
    if plan.show_progress and ctx.is_main:
        print_references(refs)
    signature_base = {"config": record["config"], "dataset": data.manifest_sha256}
    results: dict[str, VariantResult] = {}
    job = job_progress(plan, len(folds))
    for variant in plan.variants():
        if plan.composed(variant):
            results[variant.name] = compose_variant(plan, data, ctx, variant, folds, results)
            continue
        results[variant.name] = _run_variant(plan, data, ctx, variant, folds, signature_base, job)
    if ctx.is_main:
        write_tables(plan, data, results, refs)
    return results


def describe_inputs(info: ModelInfo, data: LoadedDataset, folds: Sequence[Fold]) -> None:
    """What a checkpoint says about its training input beyond the statistics: the skins it was
    recorded with, and for a model with a tactile branch the novelty calibration of that
    input on ``folds`` (:mod:`training.novelty`; none without folds)."""
    info.skins = data.sensor_ids
    if not info.config.uses_tactile or not folds:
        return
    grip = info.config.tactile_inputs == N_CHANNELS + 1
    raw = tactile_inputs(data.pairs, None, info.tactile_input, grip=grip)
    x = normalise_tactile(raw, info.tactile_mean, info.tactile_std).numpy()
    info.novelty = Novelty.build(x, [(f.train, f.test) for f in folds]).to_dict()
