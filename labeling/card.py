"""Dataset cards: the ``README.md`` beside a dataset that says what it holds and how it was made.

``vt-label`` writes one into every dataset folder (``DATASET/README.md``) and ``vt-export``
into every export. A card is built from the manifest and the trial files' ``volume_ml`` and
``label`` columns only: it holds nothing about the run (no times, no absolute paths), so the
same dataset always gets the same bytes, like the rest of the folder.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import pyarrow.parquet as pq

from labeling.contract import BIN_WIDTH_ML, Manifest, trial_files
from labeling.store import write_text_atomic

CARD_NAME = "README.md"


@dataclass(frozen=True, slots=True)
class TrialSummary:
    """One trial's line of the card; volumes in millilitres (NaN: the trial has no pairs)."""

    trial_id: str
    scenario: str
    status: str
    rig: str
    container: str
    n_pairs: int
    volume_min_ml: float
    volume_max_ml: float
    labels: tuple[int, ...]
    """The 10 ml classes its pairs fall in, sorted."""


def summarize(
    trial_id: str, volumes_ml: Sequence[float], labels: Iterable[int], manifest: Manifest
) -> TrialSummary:
    """The summary of the trial ``trial_id`` of ``manifest`` from its pairs' volumes and labels."""
    entry = next(e for e in manifest.trials if e.trial_id == trial_id)
    finite = [v for v in volumes_ml if v == v]
    return TrialSummary(
        trial_id=trial_id,
        scenario=entry.scenario,
        status=entry.status,
        rig=entry.rig,
        container=entry.container,
        n_pairs=len(volumes_ml),
        volume_min_ml=min(finite) if finite else float("nan"),
        volume_max_ml=max(finite) if finite else float("nan"),
        labels=tuple(sorted({int(x) for x in labels})),
    )


def dataset_summaries(dataset: Path, manifest: Manifest) -> list[TrialSummary]:
    """Every trial's summary, read from the ``volume_ml`` and ``label`` columns of its file."""
    out = []
    for entry, path in zip(manifest.trials, trial_files(dataset, manifest), strict=True):
        table = pq.read_table(path, columns=["volume_ml", "label"])
        out.append(
            summarize(
                entry.trial_id,
                table.column("volume_ml").to_pylist(),
                table.column("label").to_pylist(),
                manifest,
            )
        )
    return out


def _ml(value: float) -> str:
    return "-" if value != value else f"{value:.1f}"


def _classes(labels: Sequence[int]) -> str:
    if not labels:
        return "-"
    return ", ".join(str(k) for k in labels)


def _distinct(values: Iterable[str]) -> str:
    found = sorted({v for v in values if v})
    return ", ".join(found) if found else "not recorded"


def card_text(
    manifest: Manifest,
    summaries: Sequence[TrialSummary],
    *,
    title: str,
    layout: str,
    front_matter: Sequence[str] = (),
) -> str:
    """The card as Markdown. ``layout``: a paragraph on how the files are organised (the
    vt-liquid dataset or the LeRobot export); ``front_matter``: YAML lines for a dataset hub
    (without the ``---`` fences), none for a plain card."""
    lines: list[str] = []
    if front_matter:
        lines += ["---", *front_matter, "---", ""]
    per_class: dict[int, int] = {}
    for s in summaries:
        for k in s.labels:
            per_class[k] = per_class.get(k, 0) + 1
    finite = [s for s in summaries if s.n_pairs and s.volume_min_ml == s.volume_min_ml]
    scenarios = sorted({s.scenario for s in summaries})
    lines += [
        f"# {title}",
        "",
        "Visuo-tactile grasps of a cup holding liquid: each pair is a camera frame and a "
        "3 x 3 Hall-effect tactile skin frame (27 values, microtesla) taken while the gripper "
        "holds the cup, with the liquid volume at that moment and its 10 ml class.",
        "",
        layout,
        "",
        "## Contents",
        "",
        f"- trials: {len(manifest.trials)} ({', '.join(scenarios) or 'none'})",
        f"- pairs: {manifest.n_pairs}",
        f"- volumes: {_ml(min((s.volume_min_ml for s in finite), default=float('nan')))} to "
        f"{_ml(max((s.volume_max_ml for s in finite), default=float('nan')))} ml",
        f"- classes: {manifest.n_classes} ({manifest.label_rule}; bins of "
        f"{manifest.bin_width_ml:g} ml up to {manifest.max_volume_ml:g} ml)",
        "- trials per class: "
        + (", ".join(f"{k}: {n}" for k, n in sorted(per_class.items())) or "none"),
        _images(manifest),
        f"- tactile channels: {', '.join(manifest.tactile_channels[:3])}, ... "
        f"({len(manifest.tactile_channels)}, taxel-major Bx, By, Bz)",
        "",
        "## The rig",
        "",
        f"- rigs: {_distinct(e.rig for e in manifest.trials)}",
        f"- containers: {_distinct(e.container for e in manifest.trials)}",
        f"- ground truth: {_distinct(e.volume_source for e in manifest.trials)}",
        "",
        "## Provenance",
        "",
        f"- labeled by vt-label, dataset version {manifest.dataset_version}, from trial logs "
        f"of format version {manifest.format_version or 'unknown'}",
        f"- pairing tolerance {manifest.tolerance_ms:g} ms; filters: "
        + (", ".join(f"{k}={v}" for k, v in sorted(manifest.filters.items())) or "none"),
        "- every trial names its source log and that log's sha256 in `manifest.json`",
        "",
        "## Trials",
        "",
        "| trial | scenario | status | pairs | volume (ml) | classes |",
        "|---|---|---|---|---|---|",
    ]
    for s in summaries:
        volume = (
            _ml(s.volume_min_ml)
            if s.volume_min_ml == s.volume_max_ml
            else f"{_ml(s.volume_min_ml)} to {_ml(s.volume_max_ml)}"
        )
        lines.append(
            f"| {s.trial_id} | {s.scenario} | {s.status} | {s.n_pairs} | {volume} | "
            f"{_classes(s.labels)} |"
        )
    return "\n".join(lines) + "\n"


def _images(manifest: Manifest) -> str:
    """The card's line on the images: how they were made, or which trials have none."""
    made = (
        f"{manifest.image_size[1]} x {manifest.image_size[0]} JPEG, quality "
        f"{manifest.jpeg_quality}, fit `{manifest.image_fit}`, camera region "
        + (str(manifest.image_roi_px) if manifest.image_roi_px else "whole frame")
    )
    missing = len(manifest.trials_without_images)
    if not missing:
        return f"- images: {made}"
    if missing == len(manifest.trials):
        return "- images: none (recorded without a camera): tactile only"
    return f"- images: {made}; none in {missing} of {len(manifest.trials)} trials (no camera)"


VT_LIQUID_LAYOUT = (
    "Layout: `manifest.json` (label rule, statistics, one entry per trial) and "
    "`trials/<trial_id>.parquet`, one Parquet file per trial, every file with the same columns "
    "(see the project's docs/dataset.md). Class k holds ({w}k, {w}(k+1)] ml."
).format(w=f"{BIN_WIDTH_ML:g}")


def write_card(dataset: Path, manifest: Manifest) -> None:
    """Write ``DATASET/README.md`` for a vt-liquid dataset (atomically, like its manifest)."""
    text = card_text(
        manifest,
        dataset_summaries(dataset, manifest),
        title="vt-liquid visuo-tactile dataset",
        layout=VT_LIQUID_LAYOUT,
    )
    write_text_atomic(Path(dataset) / CARD_NAME, text)
