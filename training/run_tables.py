"""The tables of a run (``table.md``, ``metrics.json``): the learned variants, the closed-form
references of :mod:`training.reference` on the same folds and held-out frames, and the
split-conformal intervals of both."""

from __future__ import annotations

import sys
from typing import Any, Final

import numpy as np

from training.data import LoadedDataset
from training.folds import Fold
from training.held_out import VariantResult, held_out_rows
from training.jsonfile import write_json, write_text
from training.metrics import INTERVAL_LEVEL, IntervalCheck, interval_check
from training.plan import ExperimentPlan
from training.reference import (
    IMAGE_GRID,
    IMAGE_REFERENCE,
    INNER_FOLDS,
    ReferenceResult,
    run_image_reference,
    run_references,
)
from training.table import table_json, table_markdown

INPUT_WORDS: Final = {
    "raw": "the 27 values as logged",
    "tared": "the 27 values minus the trial's pre-contact baseline",
}


def cross_validate_references(
    plan: ExperimentPlan, data: LoadedDataset, folds: list[Fold]
) -> dict[str, dict[str, ReferenceResult]]:
    """Every reference on every tactile input of the run, on the folds and held-out frames the
    learned models use (a second or so for a whole run)."""
    rows = [held_out_rows(data, f, plan.preset.eval_frames_per_trial) for f in folds]
    out = {
        mode: run_references(data, folds, rows, mode=mode, seed=plan.seed)
        for mode in plan.tactile_inputs
    }
    if any(v.modality != "tactile" for v in plan.variants()):  # a model sees the camera
        out["image"] = {IMAGE_REFERENCE: run_image_reference(data, folds, rows, seed=plan.seed)}
    return out


def print_references(refs: dict[str, dict[str, ReferenceResult]]) -> None:
    for mode, by_kind in refs.items():
        for kind, ref in by_kind.items():
            maes = [f.mae_ml for f in ref.folds]
            print(
                f"reference {kind} ({mode} input): mean absolute error {np.mean(maes):.2f} ml "
                f"over {len(maes)} folds ({ref.seconds:.1f} s wall time)",
                file=sys.stderr,
            )


def _reference_interval(ref: ReferenceResult) -> IntervalCheck | None:
    if not ref.predictions_ml or any(len(p) == 0 for p in ref.predictions_ml):
        return None
    errors = [np.abs(p - t) for p, t in zip(ref.predictions_ml, ref.truths_ml, strict=True)]
    return interval_check(errors, [np.asarray(r) for r in ref.trial_ids], level=INTERVAL_LEVEL)


def _captions(
    plan: ExperimentPlan, data: LoadedDataset, refs: dict[str, dict[str, ReferenceResult]]
) -> tuple[str, str, str]:
    first, *others = plan.tactile_inputs
    caption = (
        f"Mean absolute volume error (ml), mean ± standard error over {plan.folds} "
        f"{plan.split} folds; preset `{plan.preset.name}`, seed {plan.seed}"
        + ("" if plan.fold_seed is None else f" (folds: seed {plan.fold_seed})")
        + ", "
        f"{data.n_trials} trials, {data.n_eval_rows} pairs"
        + "".join(
            f"; every fold also trains on {t.root} ({t.n_trials} trials, {t.n_pairs} pairs, "
            "never held out)"
            for t in data.train_only
        )
        + f". Tactile input `{first}` ({INPUT_WORDS[first]})"
    )
    caption += "".join(
        f"; columns marked ({o}): tactile input `{o}` ({INPUT_WORDS[o]})" for o in others
    )
    caption += "."
    grip = any("grip_force_n" in r.features for by in refs.values() for r in by.values())
    ref_caption = (
        "Reference estimators, closed form (numpy), on the same folds and held-out frames: "
        "`ridge` (ridge regression) and `poly2-ridge` (ridge on the standardised features, "
        "their pairwise products and squares) on the 27 tactile values of each input"
        + (" + the grip force" if grip else "")
        + (
            f"; `{IMAGE_REFERENCE}`: ridge on the stored image shrunk to "
            f"{IMAGE_GRID} x {IMAGE_GRID} RGB"
            if "image" in refs
            else ""
        )
        + f". Penalties chosen by an inner {INNER_FOLDS}-fold split, grouped by trial, of each "
        "training fold only. A learned model that does not beat them has learned no more than "
        "a linear (or quadratic) law of its input."
    )
    interval_caption = (
        f"{INTERVAL_LEVEL:.0%} split-conformal intervals: half-width = the "
        f"ceil((n + 1) · {INTERVAL_LEVEL}) / n quantile of the absolute errors over all n "
        "held-out frames of every fold (written into the all-data model's checkpoint); "
        "coverage of fold k = the share of its held-out frames within the half-width computed "
        "from the other folds' frames only (frames of a trial are correlated: this is the "
        "coverage for new trials)."
    )
    return caption, ref_caption, interval_caption


def write_tables(
    plan: ExperimentPlan,
    data: LoadedDataset,
    results: dict[str, VariantResult],
    refs: dict[str, dict[str, ReferenceResult]],
) -> None:
    caption, ref_caption, interval_caption = _captions(plan, data, refs)
    labels = {
        mode: f"image, {IMAGE_GRID} x {IMAGE_GRID} RGB"
        if mode == "image"
        else f"tactile, {mode}"
        + (" + grip force" if any("grip_force_n" in r.features for r in by.values()) else "")
        for mode, by in refs.items()
    }
    learned = {name: r.metrics for name, r in results.items()}
    ref_folds = {mode: {k: r.folds for k, r in by.items()} for mode, by in refs.items()}
    details = {
        mode: {
            k: {
                "alpha_per_fold": r.alphas,
                "features": r.features,
                "inner_folds": INNER_FOLDS,
                "seconds": r.seconds,
            }
            for k, r in by.items()
        }
        for mode, by in refs.items()
    }
    intervals: dict[str, IntervalCheck | None] = {n: r.interval for n, r in results.items()}
    for mode, by in refs.items():
        for kind, ref in by.items():
            intervals[f"reference {kind} ({mode})"] = _reference_interval(ref)
    weights = fusion_weights(results)
    write_text(
        plan.out / "table.md",
        table_markdown(
            learned,
            caption=caption,
            inputs=plan.tactile_inputs,
            references=ref_folds,
            reference_caption=ref_caption,
            reference_labels=labels,
            intervals=intervals,
            interval_caption=interval_caption,
        )
        + fusion_caption(weights, separate=plan.preset.fusion == "separate"),
    )
    write_json(
        plan.out / "metrics.json",
        {
            **table_json(
                learned,
                inputs=plan.tactile_inputs,
                references=ref_folds,
                reference_details=details,
                intervals=intervals,
            ),
            "preset": plan.preset.name,
            "split": plan.split,
            "folds": plan.folds,
            "tactile_input": plan.tactile_input,
            "tactile_inputs": list(plan.tactile_inputs),
            "interval_level": INTERVAL_LEVEL,
            "fusion_weights": weights,
        },
    )


def fusion_weights(results: dict[str, VariantResult]) -> dict[str, dict[str, Any]]:
    """Late-fused variants' image-head weights: per fold (chosen on the other folds) and over
    all folds (the all-data model's)."""
    out: dict[str, dict[str, Any]] = {}
    for name, r in results.items():
        per_fold = [f.held_out.fusion_weight if f.held_out else None for f in r.folds]
        if r.fusion_weight is not None or any(w is not None for w in per_fold):
            out[name] = {"per_fold": per_fold, "all_folds": r.fusion_weight}
    return out


def fusion_caption(weights: dict[str, dict[str, Any]], *, separate: bool = False) -> str:
    """A paragraph for table.md naming each late-fused variant's weights ("" when none);
    ``separate``: the fused variants are made of the table's own vision and tactile rows."""
    if not weights:
        return ""

    def word(w: float | None) -> str:
        return "-" if w is None else f"{w:.3f}"

    parts = [
        f"{name} {' / '.join(word(w) for w in by['per_fold'])} (all folds: {word(by['all_folds'])})"
        for name, by in weights.items()
    ]
    made = (
        "the fused rows are made of the vision and tactile rows of their task (trained "
        "separately, as those rows are; nothing else trained)"
        if separate
        else "each branch's head trained on the volume"
    )
    return (
        f"\nLate fusion: volume = touch + w · (image - touch), {made}; the image head's weight "
        "w of fold k minimises the mean absolute error on the other folds' held-out frames (the "
        "all-data model's: on all folds'): " + "; ".join(parts) + ".\n"
    )
