"""Reading a labeled dataset (``labeling/contract.py``) into memory.

:func:`load_dataset` reads every trial's Parquet file and checks it against the contract,
keeping the tactile columns and the index in memory and the JPEGs in their files
(:class:`training.image_store.ImageStore`: each read on demand, so memory does not grow with
the images); :func:`tactile_inputs` makes the model's tactile input of each
row before z-scoring (the raw values, or minus each trial's pre-contact baseline).
:mod:`training.loader` feeds the rows to the model.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from labeling.contract import (
    ARROW_SCHEMA,
    BIN_WIDTH_ML,
    IMAGE_FITS,
    MANIFEST_NAME,
    OPTIONAL_COLUMNS,
    Manifest,
    manifest_from_bytes,
    n_classes,
    read_manifest_bytes,
    trial_files,
)
from schemas.errors import ConfigError, DatasetError
from schemas.tactile import CHANNEL_NAMES, N_CHANNELS
from training.image_store import ImageStore
from training.preprocess import TACTILE_INPUTS, tactile_input

_COLUMNS = (
    "trial_id",
    "pair_index",
    "image_jpeg",
    "tactile_ut",
    "volume_ml",
    "label",
    "grip_force_n",
)
_BASELINE = "tactile_baseline_ut"


@dataclass(slots=True)
class Pairs:
    """All image/tactile pairs of a dataset, row-aligned."""

    trial_id: np.ndarray
    """(N,) trial ids (str objects)."""
    pair_index: np.ndarray
    image_jpeg: ImageStore | list[bytes]
    """Each row's stored JPEG (None: a row without an image, dataset 1.3); from a loaded
    dataset an :class:`ImageStore`, which reads each from its file when indexed."""
    tactile_ut: np.ndarray
    """(N, 27) float32, microtesla, schemas.tactile order."""
    tactile_baseline_ut: np.ndarray
    """(N, 27) float32: each row's trial's pre-contact baseline; NaN rows where the trial has
    none (a log without approach frames, or a dataset older than 1.1)."""
    volume_ml: np.ndarray
    """(N,) float64 ground-truth volume."""
    label: np.ndarray
    """(N,) int64 10 ml class."""
    grip_force_n: np.ndarray | None = None
    """(N,) float32: the gripper's measured force at each pair (N), as labeled."""

    def __len__(self) -> int:
        return len(self.volume_ml)

    @staticmethod
    def concat(parts: Sequence[Pairs]) -> Pairs:
        """The rows of ``parts`` one after the other (no grip force where a part has none)."""
        grips = [p.grip_force_n for p in parts if p.grip_force_n is not None]
        return Pairs(
            trial_id=np.concatenate([p.trial_id for p in parts]),
            pair_index=np.concatenate([p.pair_index for p in parts]),
            image_jpeg=_concat_images([p.image_jpeg for p in parts]),
            tactile_ut=np.concatenate([p.tactile_ut for p in parts]),
            tactile_baseline_ut=np.concatenate([p.tactile_baseline_ut for p in parts]),
            volume_ml=np.concatenate([p.volume_ml for p in parts]),
            label=np.concatenate([p.label for p in parts]),
            grip_force_n=np.concatenate(grips) if len(grips) == len(parts) else None,
        )


def stored_image(pairs: Pairs, row: int) -> bytes:
    """The JPEG of ``row``; DatasetError (one line) where the row has none (a trial recorded
    without a camera): only tactile models read such rows."""
    jpeg: bytes | None = pairs.image_jpeg[row]
    if jpeg is None:
        raise DatasetError(
            f"trial {pairs.trial_id[row]} pair {pairs.pair_index[row]} has no image (recorded "
            "without a camera): train a tactile model on it"
        )
    return jpeg


def _concat_images(
    parts: Sequence[ImageStore | list[bytes]],
) -> ImageStore | list[bytes]:
    if all(isinstance(p, ImageStore) for p in parts):
        return ImageStore.concat([p for p in parts if isinstance(p, ImageStore)])
    return [b for p in parts for b in p]


@dataclass(frozen=True, slots=True)
class TrainOnlySource:
    """A dataset whose pairs are added to the training side of every fold and never held out
    (``vt-train --train-also``)."""

    root: Path
    manifest_sha256: str
    n_pairs: int
    n_trials: int
    sensor_ids: tuple[str, ...] = ()
    """The skins its trials were recorded with (:attr:`Manifest.sensor_ids`)."""


@dataclass(slots=True)
class LoadedDataset:
    root: Path
    manifest: Manifest
    manifest_sha256: str
    """The manifest's digest; with train-only sources, the digest of all the manifests'."""
    pairs: Pairs
    train_only: tuple[TrainOnlySource, ...] = ()
    """Datasets appended after the evaluated one's rows (:func:`with_train_only`)."""

    @property
    def sensor_ids(self) -> list[str]:
        """The skins of every trial trained on: the evaluated dataset's and the train-only
        sources'."""
        return sorted(
            {*self.manifest.sensor_ids, *(s for t in self.train_only for s in t.sensor_ids)}
        )

    @property
    def n_trials(self) -> int:
        """The trials of the evaluated dataset (train-only sources not counted)."""
        return len(self.manifest.trials)

    @property
    def n_eval_rows(self) -> int:
        """The rows of the evaluated dataset: the first ones; the train-only rows follow."""
        return len(self.pairs) - sum(s.n_pairs for s in self.train_only)

    def rows_by_trial(self, rows: np.ndarray | None = None) -> list[np.ndarray]:
        """Row indices grouped by trial (in first-seen order), restricted to ``rows`` if given."""
        rows = np.arange(len(self.pairs)) if rows is None else np.asarray(rows)
        ids = self.pairs.trial_id[rows]
        groups: dict[str, list[int]] = {}
        for r, t in zip(rows.tolist(), ids.tolist(), strict=True):
            groups.setdefault(t, []).append(r)
        return [np.asarray(v, dtype=np.int64) for v in groups.values()]


def _check_schema(path: Path) -> pa.Schema:
    try:
        schema = pq.read_schema(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise DatasetError(f"{path}: not a Parquet file ({exc})") from None
    for want in ARROW_SCHEMA:
        idx = schema.get_field_index(want.name)
        if idx < 0 and want.name in OPTIONAL_COLUMNS:
            continue  # an older minor version: read as NaN
        if idx < 0:
            raise DatasetError(f"{path}: column {want.name!r} missing (see labeling/contract.py)")
        got = schema.field(idx)
        if not got.type.equals(want.type):
            raise DatasetError(
                f"{path}: column {want.name!r} is {got.type}, the contract says {want.type}"
            )
    return schema


def _floats(column: pa.ChunkedArray) -> np.ndarray:
    """A fixed-size list column of 27 float32 as ``(N, 27)`` float32."""
    flat = column.combine_chunks().flatten().to_numpy(zero_copy_only=False)
    return flat.astype(np.float32).reshape(-1, N_CHANNELS)


def _read_trial(path: Path, trial_id: str) -> Pairs:
    has_baseline = _BASELINE in _check_schema(path).names
    try:
        table = pq.read_table(path, columns=[*_COLUMNS, *([_BASELINE] if has_baseline else [])])
    except (pa.ArrowInvalid, OSError) as exc:
        raise DatasetError(f"{path}: unreadable ({exc})") from None
    ids = table.column("trial_id").to_numpy(zero_copy_only=False)
    if len(ids) and not (ids == trial_id).all():
        raise DatasetError(
            f"{path}: holds rows of trial {ids[ids != trial_id][0]!r}, manifest says {trial_id!r}"
        )
    tactile = _floats(table.column("tactile_ut"))
    if has_baseline:
        baseline = _floats(table.column(_BASELINE))
    else:
        baseline = np.full(tactile.shape, np.nan, dtype=np.float32)
    return Pairs(
        trial_id=ids.astype(object),
        pair_index=table.column("pair_index").to_numpy().astype(np.int32),
        image_jpeg=ImageStore.of_trial(path, table.column("image_jpeg")),
        tactile_ut=tactile,
        tactile_baseline_ut=baseline,
        volume_ml=table.column("volume_ml").to_numpy().astype(np.float64),
        label=table.column("label").to_numpy().astype(np.int64),
        grip_force_n=table.column("grip_force_n").to_numpy().astype(np.float32),
    )


def load_dataset(root: Path) -> LoadedDataset:
    """Read and check a ``vt-label`` dataset; raises DatasetError naming the first problem."""
    root = Path(root)
    if not root.exists():
        raise DatasetError(f"{root}: no such dataset folder")
    if not root.is_dir():
        raise DatasetError(f"{root}: not a folder (a dataset is a folder with {MANIFEST_NAME})")
    raw = read_manifest_bytes(root)  # a regular file, read once: what is parsed is what is hashed
    manifest = manifest_from_bytes(raw, source=root / MANIFEST_NAME)
    sha = hashlib.sha256(raw).hexdigest()
    check_manifest(root, manifest)
    files = trial_files(root, manifest)
    if not files:
        raise DatasetError(f"{root}: the manifest lists no trials")
    parts = []
    for path, entry in zip(files, manifest.trials, strict=True):
        part = _read_trial(path, entry.trial_id)
        rows = len(part)
        if rows != entry.n_pairs:
            raise DatasetError(
                f"{root}: {entry.file} holds {rows} pairs, the manifest says {entry.n_pairs}"
            )
        parts.append(part)
    pairs = Pairs.concat(parts)
    _check_values(root, pairs, manifest)
    return LoadedDataset(root=root, manifest=manifest, manifest_sha256=sha, pairs=pairs)


_SAME_LABELLING: Final = (
    "max_volume_ml",
    "bin_width_ml",
    "n_classes",
    "label_rule",
    "image_size",
    "image_fit",
    "image_roi_px",
    "grip_window_s",
)
"""What a train-only dataset must share with the evaluated one: the labels, the images' size,
fit and camera region, and the grip input mean the same in both."""


def with_train_only(data: LoadedDataset, roots: Sequence[Path]) -> LoadedDataset:
    """``data`` with the pairs of the datasets at ``roots`` appended, to be trained on in every
    fold and never held out. Refused (DatasetError, one line) where a dataset's labelling
    differs (:data:`_SAME_LABELLING`) or where it shares a trial with another: a trial on both
    sides would leak into its own held-out score."""
    if not roots:
        return data
    parts = [data]
    evaluated = set(data.pairs.trial_id.tolist())
    seen = set(evaluated)
    for root in roots:
        extra = load_dataset(root)
        for name in _SAME_LABELLING:
            mine, theirs = getattr(data.manifest, name), getattr(extra.manifest, name)
            if mine != theirs:
                raise DatasetError(
                    f"--train-also {root}: {name} is {theirs!r}, {data.root}'s is {mine!r}; "
                    "label both with the same vt-label options"
                )
        shared = sorted(set(extra.pairs.trial_id.tolist()) & seen)
        if shared:
            raise DatasetError(
                f"--train-also {root}: {len(shared)} of its trials (first {shared[0]}) are "
                f"also in {data.root if shared[0] in evaluated else 'an earlier --train-also'}; "
                "a trial cannot be both trained on and held out"
            )
        seen.update(extra.pairs.trial_id.tolist())
        parts.append(extra)
    pairs = Pairs.concat([p.pairs for p in parts])
    digest = hashlib.sha256(":".join(p.manifest_sha256 for p in parts).encode()).hexdigest()
    sources = tuple(
        TrainOnlySource(
            p.root, p.manifest_sha256, len(p.pairs), p.n_trials, tuple(p.manifest.sensor_ids)
        )
        for p in parts[1:]
    )
    return LoadedDataset(data.root, data.manifest, digest, pairs, (*data.train_only, *sources))


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _is_count(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _check_statistics(root: Path, name: str, values: object, *, optional: bool) -> None:
    if optional and values == []:
        return
    if (
        not isinstance(values, list)
        or len(values) != N_CHANNELS
        or not all(_is_number(v) for v in values)
    ):
        shown = f"{len(values)} values" if isinstance(values, list) else repr(values)[:40]
        raise DatasetError(
            f"{root}: manifest {name} is {shown}, not {N_CHANNELS} finite numbers (one per "
            "tactile channel)"
        )
    if name.endswith("_std") and not all(v >= 0 for v in values):
        raise DatasetError(f"{root}: manifest {name} has a negative standard deviation")


def inside(root: Path, relative: str) -> Path | None:
    """``root / relative`` when it names a path inside ``root`` (after resolving symlinks),
    else None: an absolute path, ``..`` or a symlink out of the folder."""
    rel = Path(relative)
    if not relative or rel.is_absolute() or ".." in rel.parts:
        return None
    path = root / rel
    try:
        resolved = path.resolve(strict=False)
        base = root.resolve(strict=True)
    except (OSError, RuntimeError):  # a symlink loop
        return None
    return path if resolved.is_relative_to(base) and resolved != base else None


def check_manifest(root: Path, manifest: Manifest) -> None:
    """The manifest's own consistency, before any trial file is opened: field types, the
    class count, the image size, the tactile statistics and channel order, and trial entries
    that are unique and name files inside the dataset folder. Raises DatasetError naming the
    first problem."""
    if not _is_number(manifest.max_volume_ml) or manifest.max_volume_ml <= 0:
        raise DatasetError(
            f"{root}: manifest max_volume_ml {manifest.max_volume_ml!r} is not a positive number"
        )
    if not _is_number(manifest.bin_width_ml) or manifest.bin_width_ml != BIN_WIDTH_ML:
        raise DatasetError(
            f"{root}: manifest bin_width_ml {manifest.bin_width_ml!r}, the label rule's is "
            f"{BIN_WIDTH_ML:g} ml"
        )
    if manifest.n_classes != n_classes(manifest.max_volume_ml):
        raise DatasetError(
            f"{root}: manifest n_classes {manifest.n_classes} disagrees with max_volume_ml "
            f"{manifest.max_volume_ml} ({n_classes(manifest.max_volume_ml)} classes)"
        )
    size = manifest.image_size
    if len(size) != 2 or not all(_is_count(v) and v >= 8 for v in size):
        raise DatasetError(f"{root}: manifest image_size {list(size)} is not (height, width)")
    if manifest.image_fit not in IMAGE_FITS:
        raise DatasetError(
            f"{root}: manifest image_fit {manifest.image_fit!r} is not one of "
            f"{', '.join(IMAGE_FITS)}"
        )
    roi = manifest.image_roi_px
    if roi is not None and not (
        isinstance(roi, list)
        and len(roi) == 4
        and all(isinstance(v, int) and not isinstance(v, bool) for v in roi)
        and roi[2] > 0
        and roi[3] > 0
    ):
        raise DatasetError(f"{root}: manifest image_roi_px {roi!r} is not [x, y, width, height]")
    empty = manifest.n_pairs == 0  # no pairs, no statistics (refused below, for that)
    _check_statistics(root, "tactile_mean", manifest.tactile_mean, optional=empty)
    _check_statistics(root, "tactile_std", manifest.tactile_std, optional=empty)
    _check_statistics(root, "tactile_tared_mean", manifest.tactile_tared_mean, optional=True)
    _check_statistics(root, "tactile_tared_std", manifest.tactile_tared_std, optional=True)
    if list(manifest.tactile_channels) != list(CHANNEL_NAMES):
        raise DatasetError(
            f"{root}: manifest tactile_channels are not the format's channel order "
            "(schemas/tactile.py); relabel with this vt-label"
        )
    if not isinstance(manifest.trials, list):
        raise DatasetError(f"{root}: manifest trials is not a list")
    ids: set[str] = set()
    files: set[str] = set()
    for entry in manifest.trials:
        if not isinstance(entry.trial_id, str) or not entry.trial_id:
            raise DatasetError(f"{root}: manifest trial id {entry.trial_id!r} is not a name")
        if not isinstance(entry.file, str) or inside(root, entry.file) is None:
            raise DatasetError(
                f"{root}: manifest entry {entry.trial_id} names {entry.file!r}, which is not a "
                "file inside the dataset folder; refusing to open it"
            )
        if not _is_count(entry.n_pairs):
            raise DatasetError(
                f"{root}: manifest entry {entry.trial_id} n_pairs {entry.n_pairs!r} is not a count"
            )
        if entry.trial_id in ids or entry.file in files:
            raise DatasetError(f"{root}: manifest lists trial {entry.trial_id} twice")
        ids.add(entry.trial_id)
        files.add(entry.file)
    total = sum(e.n_pairs for e in manifest.trials)
    if manifest.n_pairs != total:
        raise DatasetError(
            f"{root}: manifest n_pairs {manifest.n_pairs!r}, its trials hold {total}"
        )


VOLUME_MARGIN_ML: Final = 5 * BIN_WIDTH_ML
"""How far a ground-truth volume may lie above ``max_volume_ml`` (below 0: one bin) before the dataset is
refused as inconsistent. An open-loop fill to the top of the range runs past it (the pump's
latency, its per-trial flow error: 160 ml measured at 15 ml/s), and those pairs are real
ground truth in the last class; a volume of several times the range is a broken dataset."""


def _check_values(root: Path, pairs: Pairs, manifest: Manifest) -> None:
    if len(pairs) == 0:
        raise DatasetError(f"{root}: the dataset holds no pairs")
    if not np.isfinite(pairs.tactile_ut).all():
        raise DatasetError(f"{root}: non-finite tactile values")
    baseline = np.asarray(pairs.tactile_baseline_ut)
    if baseline.shape != (len(pairs), N_CHANNELS):
        raise DatasetError(
            f"{root}: tactile baselines of shape {baseline.shape}, expected "
            f"({len(pairs)}, {N_CHANNELS}): one baseline of {N_CHANNELS} values per pair"
        )
    finite = np.isfinite(baseline)
    partial = finite.any(axis=1) & ~finite.all(axis=1)
    if partial.any():
        row = int(np.flatnonzero(partial)[0])
        raise DatasetError(
            f"{root}: trial {pairs.trial_id[row]} pair {pairs.pair_index[row]}: the tactile "
            "baseline is finite on some channels only (a baseline is 27 values, or NaN: none)"
        )
    if not np.isfinite(pairs.volume_ml).all():
        raise DatasetError(f"{root}: non-finite volumes")
    low, high = -BIN_WIDTH_ML, manifest.max_volume_ml + VOLUME_MARGIN_ML
    outside = (pairs.volume_ml < low) | (pairs.volume_ml > high)
    if outside.any():
        row = int(np.flatnonzero(outside)[0])
        raise DatasetError(
            f"{root}: trial {pairs.trial_id[row]} pair {pairs.pair_index[row]}: volume "
            f"{pairs.volume_ml[row]:g} ml lies far outside the manifest's range 0.."
            f"{manifest.max_volume_ml:g} ml ({int(outside.sum())} pairs; the labels would "
            "clip them)"
        )
    bad = (pairs.label < 0) | (pairs.label >= manifest.n_classes)
    if bad.any():
        raise DatasetError(
            f"{root}: label {int(pairs.label[bad][0])} outside 0..{manifest.n_classes - 1}"
        )


# -- the tactile input -------------------------------------------------------------------------


def trials_without_baseline(pairs: Pairs, rows: np.ndarray | None = None) -> list[str]:
    """Trial ids (sorted) among ``rows`` (default: all) whose pairs have no pre-contact baseline."""
    rows = np.arange(len(pairs)) if rows is None else np.asarray(rows, dtype=np.int64)
    missing = ~np.isfinite(pairs.tactile_baseline_ut[rows]).all(axis=1)
    return sorted(set(pairs.trial_id[rows][missing].tolist()))


def baseline_refusal(n_missing: int, n_trials: int, example: str) -> str:
    """The one line that refuses the tared input on trials without a baseline."""
    return (
        f"{n_missing} of {n_trials} trials have no pre-contact baseline for the tared tactile "
        f"input (first: {example}; their logs have no approach-phase tactile frames, or the "
        "dataset predates dataset version 1.1: relabel with vt-label); use --tactile raw"
    )


def tactile_inputs(
    pairs: Pairs, rows: np.ndarray | None, mode: str, *, grip: bool = False
) -> np.ndarray:
    """The model's tactile input of ``rows`` (default: all) before z-scoring, float32 ``(n, 27)``
    (``(n, 28)`` with ``grip``: the gripper's measured force appended):
    :func:`training.preprocess.tactile_input` of each row's values and its trial's baseline.

    The training loop, its statistics and the reference estimators all take the input from
    here; the serving path applies the same :func:`~training.preprocess.tactile_input`. Raises
    :class:`DatasetError` (one line naming how many trials) for ``tared`` when some trials of
    ``rows`` have no baseline, :class:`ConfigError` for an unknown mode.
    """
    if mode not in TACTILE_INPUTS:
        raise ConfigError(f"tactile input {mode!r}: choose one of {', '.join(TACTILE_INPUTS)}")
    rows = np.arange(len(pairs)) if rows is None else np.asarray(rows, dtype=np.int64)
    grip_n = None
    if grip:
        if pairs.grip_force_n is None:
            raise DatasetError("the dataset has no grip_force_n column for a grip-force model")
        grip_n = pairs.grip_force_n[rows]
    if mode == "raw":
        return tactile_input(pairs.tactile_ut[rows], None, mode, grip_force_n=grip_n)
    missing = trials_without_baseline(pairs, rows)
    if missing:
        n_trials = len(set(pairs.trial_id[rows].tolist()))
        raise DatasetError(baseline_refusal(len(missing), n_trials, missing[0]))
    return tactile_input(
        pairs.tactile_ut[rows], pairs.tactile_baseline_ut[rows], mode, grip_force_n=grip_n
    )


def manifest_trials_without_baseline(manifest: Manifest) -> list[str]:
    """Trial ids of the manifest with pairs but no pre-contact baseline (``counts``'
    ``baseline_frames`` is 0 or, before dataset 1.1, absent): checked before loading pairs."""
    return [
        e.trial_id
        for e in manifest.trials
        if e.n_pairs > 0 and int(e.counts.get("baseline_frames", 0)) == 0
    ]
