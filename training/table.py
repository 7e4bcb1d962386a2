"""The paper's Table 1 layout: rows classification / regression / multi-task, columns vision /
tactile / fused; each cell the mean absolute volume error (ml) +/- standard error over folds.

A run that trains a second tactile input (``tared`` and ``raw``) names the second input's
variants with a suffix (``tactile-multi-raw``) and shows them as extra columns
(``tactile (raw)``, ``fused (raw)``); vision-only variants do not depend on it. Below the
learned cells: the reference estimators of :mod:`training.reference` on the same folds and
frames, and the split-conformal intervals with their leave-one-fold-out coverage.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Final

from training.metrics import FoldMetrics, IntervalCheck, mean_se
from training.variants import MODALITIES, TASKS

ROW_NAMES: Final = {"cls": "classification", "reg": "regression", "multi": "multi-task"}
METRIC: Final = "mean absolute volume error, ml (mean and standard error over folds)"


def variant_name(modality: str, task: str, tactile_input: str | None = None) -> str:
    """``<modality>-<task>``; ``-<input>`` appended for a run's second tactile input."""
    base = f"{modality}-{task}"
    return base if tactile_input is None or modality == "vision" else f"{base}-{tactile_input}"


def columns(inputs: Sequence[str] = ("raw",)) -> list[tuple[str, str, str | None]]:
    """``(header, modality, suffix)`` per column: the modalities for the first input, then
    tactile and fused again for each further input (suffix: the input's name)."""
    cols: list[tuple[str, str, str | None]] = [(m, m, None) for m in MODALITIES]
    for extra in inputs[1:]:
        cols += [(f"{m} ({extra})", m, extra) for m in MODALITIES if m != "vision"]
    return cols


def _json_column(modality: str, suffix: str | None) -> str:
    return modality if suffix is None else f"{modality}-{suffix}"


def _cell(folds: list[FoldMetrics] | None) -> str:
    if not folds:
        return "-"
    mean, se = mean_se([f.mae_ml for f in folds])
    return f"{mean:.2f} ± {se:.2f}" if math.isfinite(se) else f"{mean:.2f}"


def _summary(folds: list[FoldMetrics], variant: str) -> dict[str, Any]:
    mean, se = mean_se([f.mae_ml for f in folds])
    return {
        "variant": variant,
        "mae_ml_mean": mean,
        "mae_ml_se": se if math.isfinite(se) else None,
        "folds": len(folds),
        "per_fold": [f.to_dict() for f in folds],
    }


def learned_markdown(results: dict[str, list[FoldMetrics]], inputs: Sequence[str]) -> list[str]:
    cols = columns(inputs)
    lines = [
        "| task \\ input | " + " | ".join(h for h, _, _ in cols) + " |",
        "|---|" + "---:|" * len(cols),
    ]
    for task in TASKS:
        cells = [_cell(results.get(variant_name(m, task, s))) for _, m, s in cols]
        lines.append(f"| {ROW_NAMES[task]} | " + " | ".join(cells) + " |")
    return lines


def references_markdown(
    references: dict[str, dict[str, list[FoldMetrics]]], labels: dict[str, str] | None = None
) -> list[str]:
    """``references``: ``{input: {reference: folds}}``; ``labels``: how each input reads."""
    lines = ["| reference | input | MAE (ml) |", "|---|---|---:|"]
    for mode, by_kind in references.items():
        for kind, folds in by_kind.items():
            lines.append(f"| {kind} | {(labels or {}).get(mode, mode)} | {_cell(folds)} |")
    return lines


def intervals_markdown(intervals: dict[str, IntervalCheck | None]) -> list[str]:
    """The interval table of :class:`IntervalCheck` values (:func:`interval_rows`)."""
    return interval_rows({n: None if c is None else c.to_dict() for n, c in intervals.items()})


def interval_rows(intervals: dict[str, dict[str, Any] | None]) -> list[str]:
    """The interval table: each variant's half-width (ml) and its leave-one-fold-out coverage,
    from :meth:`IntervalCheck.to_dict` entries as ``metrics.json`` holds them (an infinite
    value read back from JSON is null: shown as ``-``)."""
    lines = [
        "| model | half-width (ml) | coverage per fold | coverage, mean |",
        "|---|---:|---|---:|",
    ]
    for name, check in intervals.items():
        if check is None:
            lines.append(f"| {name} | - | no held-out predictions recorded | - |")
            continue
        width, mean = check.get("half_width_ml"), check.get("coverage_mean")
        width_text = "-" if width is None else f"{width:.2f}" if math.isfinite(width) else "inf"
        mean_text = f"{mean:.2f}" if mean is not None and math.isfinite(mean) else "-"
        per = " / ".join(f"{c:.2f}" for c in check.get("coverage_per_fold") or []) or "-"
        lines.append(f"| {name} | {width_text} | {per} | {mean_text} |")
    return lines


def table_markdown(
    results: dict[str, list[FoldMetrics]],
    *,
    caption: str,
    inputs: Sequence[str] = ("raw",),
    references: dict[str, dict[str, list[FoldMetrics]]] | None = None,
    reference_caption: str = "",
    reference_labels: dict[str, str] | None = None,
    intervals: dict[str, IntervalCheck | None] | None = None,
    interval_caption: str = "",
) -> str:
    """Table 1 as Markdown (variants not trained show as ``-``), then the references and the
    intervals when given."""
    lines = [caption, "", *learned_markdown(results, inputs)]
    if references:
        lines += ["", reference_caption, "", *references_markdown(references, reference_labels)]
    if intervals:
        lines += ["", interval_caption, "", *intervals_markdown(intervals)]
    return "\n".join(lines) + "\n"


def table_json(
    results: dict[str, list[FoldMetrics]],
    *,
    inputs: Sequence[str] = ("raw",),
    references: dict[str, dict[str, list[FoldMetrics]]] | None = None,
    reference_details: dict[str, dict[str, dict[str, Any]]] | None = None,
    intervals: dict[str, IntervalCheck | None] | None = None,
) -> dict[str, Any]:
    """``{"metric", "rows": {row: {column: {variant, mae_ml_mean, mae_ml_se, folds,
    per_fold}}}}`` for trained variants (columns ``vision``, ``tactile``, ``fused``, and
    ``tactile-raw``, ``fused-raw`` for a second input); with references,
    ``"references": {reference: {input: {...same, plus reference_details}}}`` (input: a
    tactile input, or ``image`` for the image reference); with
    intervals, ``"intervals": {model: IntervalCheck.to_dict() or None}``."""
    rows: dict[str, dict[str, Any]] = {}
    for task in TASKS:
        row: dict[str, Any] = {}
        for _, m, s in columns(inputs):
            name = variant_name(m, task, s)
            folds = results.get(name)
            if folds:
                row[_json_column(m, s)] = _summary(folds, name)
        rows[ROW_NAMES[task]] = row
    out: dict[str, Any] = {"metric": METRIC, "rows": rows}
    if references is not None:
        refs: dict[str, dict[str, Any]] = {}
        for mode, by_kind in references.items():
            for kind, folds in by_kind.items():
                if not folds:
                    continue
                extra = (reference_details or {}).get(mode, {}).get(kind, {})
                name = f"reference-{kind}" if mode == "image" else f"reference-{kind}-{mode}"
                refs.setdefault(kind, {})[mode] = {
                    **_summary(folds, name),
                    **extra,
                }
        out["references"] = refs
    if intervals is not None:
        out["intervals"] = {k: None if v is None else v.to_dict() for k, v in intervals.items()}
    return out


def _json_cell(cell: dict[str, Any] | None) -> str:
    if not cell:
        return "-"
    mean, se = cell.get("mae_ml_mean"), cell.get("mae_ml_se")
    if mean is None or not math.isfinite(mean):
        return "-"
    return f"{mean:.2f}" if se is None else f"{mean:.2f} ± {se:.2f}"


def _reads(column: str, inputs: Sequence[str]) -> list[str]:
    """The reference inputs a learned column's models read: ``image`` and/or a tactile input."""
    modality, _, suffix = column.partition("-")
    touch = suffix or (inputs[0] if inputs else "raw")
    return {"vision": ["image"], "tactile": [touch]}.get(modality, ["image", touch])


def console_lines(table: dict[str, Any]) -> list[str]:
    """What ``vt-train`` prints of its run's table (``metrics.json``'s :func:`table_json` with
    ``tactile_inputs``): the learned cells of the trained rows, the references, and one line
    for each learned model whose mean error is not below that of the best reference of the
    inputs it reads ("tactile-multi (11.68 ml) does not beat the ridge reference (8.24 ml)")."""
    inputs = list(table.get("tactile_inputs") or ["raw"])
    rows = {name: row for name, row in (table.get("rows") or {}).items() if row}
    cols = [c for c in columns(inputs) if any(_json_column(c[1], c[2]) in r for r in rows.values())]
    lines: list[str] = []
    if rows:
        head = ["task \\ input", *(h for h, _, _ in cols)]
        body = [
            [name, *(_json_cell(row.get(_json_column(m, s))) for _, m, s in cols)]
            for name, row in rows.items()
        ]
        widths = [max(len(r[i]) for r in [head, *body]) for i in range(len(head))]
        for r in [head, *body]:
            cells = "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True))
            lines.append(("  " + cells).rstrip())
    refs = table.get("references") or {}
    best: dict[str, tuple[float, str]] = {}  # input -> (mae, reference)
    parts = []
    for kind, by_mode in refs.items():
        for mode, cell in by_mode.items():
            parts.append(f"{kind if mode == 'image' else f'{kind} ({mode})'} {_json_cell(cell)}")
            mean = cell.get("mae_ml_mean")
            if mean is not None and math.isfinite(mean) and mean < best.get(mode, (math.inf,))[0]:
                best[mode] = (mean, kind)
    if parts:
        lines.append("  references: " + ", ".join(parts))
    for row in rows.values():
        for column, cell in row.items():
            mean = cell.get("mae_ml_mean")
            known = [best[i] for i in _reads(column, inputs) if i in best]
            if mean is None or not math.isfinite(mean) or not known:
                continue
            ref_mae, kind = min(known)
            if mean >= ref_mae:
                lines.append(
                    f"{cell.get('variant', column)} ({mean:.2f} ml) does not beat the {kind} "
                    f"reference ({ref_mae:.2f} ml) on these folds"
                )
    return lines
