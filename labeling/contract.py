"""The dataset contract: what ``vt-label`` writes and ``vt-train`` reads.

A dataset is a folder::

    DATASET/
      manifest.json
      trials/<trial_id>.parquet      one file per trial

Every Parquet file has exactly :data:`ARROW_SCHEMA`. The manifest (see :class:`Manifest`) holds the
label rule, the class count, per-trial counts and the tactile statistics. The training package
imports only this module of ``labeling``.

Versions: a reader accepts any minor version of its major. 1.1 added the ``tactile_baseline_ut``
column (a 1.0 file lacks it: read it as NaN, :data:`OPTIONAL_COLUMNS`), the camera region
(``image_roi_px``) and the tared-input statistics; 1.2 the grip window (``grip_window_s``: the
``grip_force_n`` column is the mean of the gripper's readings over it; an older manifest reads
as 0, the newest reading); 1.3 rows without an image (a trial recorded without a camera:
``image_jpeg`` and ``image_time_ns`` null, counted in ``counts["no_image"]``, and the
manifest's ``has_images`` false; an older dataset has an image on every row); 1.4 the commands
in force at each row (:data:`COMMAND_COLUMNS`: ``pump_on``, ``pump_flow_ml_s``,
``grip_command_force_n``; an older file lacks them, and a reader that needs them says so).
Fields a reader does not know are ignored.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Final, Literal

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import simplejpeg

from schemas.errors import DatasetError
from schemas.files import FileReadError, read_regular
from schemas.metadata import MAX_VOLUME_ML
from schemas.tactile import CHANNEL_NAMES, N_CHANNELS

DATASET_VERSION: Final = "1.4"
MANIFEST_NAME: Final = "manifest.json"
TRIALS_DIR: Final = "trials"
BIN_WIDTH_ML: Final = 10.0
IMAGE_SIZE: Final = (256, 256)
"""(height, width) of the stored JPEGs."""
JPEG_QUALITY: Final = 90
IMAGE_FITS: Final = ("crop", "squash")
"""How a camera frame becomes the stored square: see :func:`fit_image`."""
IMAGE_ROIS: Final = ("log", "none")
"""Which camera region frames are cut to before fitting: the log's ``camera_roi_px``, or none."""

ARROW_SCHEMA: Final = pa.schema(
    [
        pa.field("trial_id", pa.string(), nullable=False),
        pa.field("pair_index", pa.int32(), nullable=False),
        pa.field("log_time_ns", pa.int64(), nullable=False),  # the tactile frame's log time
        # the paired camera frame's log time and bytes, re-encoded at image_size; both null in
        # a row without an image (a trial recorded without a camera, 1.3)
        pa.field("image_time_ns", pa.int64(), nullable=True),
        pa.field("image_jpeg", pa.binary(), nullable=True),
        pa.field("tactile_ut", pa.list_(pa.float32(), N_CHANNELS), nullable=False),
        # the trial's pre-contact baseline (the same on every row of a trial; NaN: none)
        pa.field("tactile_baseline_ut", pa.list_(pa.float32(), N_CHANNELS), nullable=False),
        pa.field("volume_ml", pa.float64(), nullable=False),
        pa.field("label", pa.int16(), nullable=False),
        # simulator|premeasured|pump_integral|scale
        pa.field("volume_source", pa.string(), nullable=False),
        pa.field("phase", pa.string(), nullable=False),
        pa.field("grip_force_n", pa.float32(), nullable=False),
        pa.field("flags", pa.string(), nullable=False),  # "" or comma-separated: slip,deformation
        pa.field("scenario", pa.string(), nullable=False),  # static|fill
        # the commands in force at log_time_ns (the newest at or before it, 1.4): the pump's
        # last PumpState (off and 0 ml/s before any) and the gripper's last GripperCommand
        # force (NaN before any)
        pa.field("pump_on", pa.bool_(), nullable=False),
        pa.field("pump_flow_ml_s", pa.float32(), nullable=False),
        pa.field("grip_command_force_n", pa.float32(), nullable=False),
    ]
)
COMMAND_COLUMNS: Final = ("pump_on", "pump_flow_ml_s", "grip_command_force_n")
"""The commands in force at each row (1.4): a dataset's actions."""
OPTIONAL_COLUMNS: Final = ("tactile_baseline_ut", *COMMAND_COLUMNS)
"""Columns added in a minor version: a file of an older minor lacks them (the baseline reads
as NaN; the commands are absent, see :func:`has_commands`)."""


def n_classes(max_volume_ml: float) -> int:
    """Classes for volumes in [0, max_volume_ml]: class 0 is 0-10 ml, class 1 is (10, 20] ..."""
    return max(1, math.ceil(max_volume_ml / BIN_WIDTH_ML))


def volume_to_label(volume_ml: float, max_volume_ml: float) -> int:
    """The paper's 10 ml bins: 0-10 ml is class 0, 11-20 ml class 1, ...

    For non-integer volumes the bins are left-open, right-closed: class k holds
    ``(10k, 10(k+1)]`` for k >= 1 and class 0 holds ``[0, 10]``. So 10.0 is class 0, 10.4 is
    class 1 (on integer volumes this is exactly the paper's rule). Volumes above the maximum fall
    in the last class; negative volumes (sensor noise around empty) in class 0.
    """
    if not math.isfinite(volume_ml):
        raise ValueError(f"volume {volume_ml} is not finite")
    k = math.ceil(volume_ml / BIN_WIDTH_ML) - 1
    return int(min(max(k, 0), n_classes(max_volume_ml) - 1))


def label_to_centre_ml(label: int) -> float:
    """Centre of a class's bin, the prediction of a classification-only model."""
    return BIN_WIDTH_ML * label + BIN_WIDTH_ML / 2


def clip_roi(roi_px: Sequence[int], frame_hw: tuple[int, int]) -> tuple[int, int, int, int]:
    """``[x, y, width, height]`` clipped to a frame of ``(height, width)``; ValueError if empty."""
    if len(roi_px) != 4:
        raise ValueError(f"a camera region is [x, y, width, height], got {list(roi_px)}")
    x, y, w, h = (int(v) for v in roi_px)
    x0, y0 = max(x, 0), max(y, 0)
    x1, y1 = min(x + w, frame_hw[1]), min(y + h, frame_hw[0])
    if x1 - x0 < 8 or y1 - y0 < 8:
        raise ValueError(
            f"camera region {[x, y, w, h]} leaves less than 8 x 8 px of a "
            f"{frame_hw[1]} x {frame_hw[0]} frame"
        )
    return x0, y0, x1 - x0, y1 - y0


def decode_jpeg(
    data: bytes | bytearray | memoryview, *, channels: Literal["BGR", "RGB"] = "BGR"
) -> np.ndarray | None:
    """Compressed frame bytes to a uint8 ``(H, W, 3)`` array in ``channels`` order, or None when
    they do not decode.

    JPEG goes through simplejpeg (libjpeg-turbo with its SIMD paths): the same pixels as
    ``cv2.imdecode`` (same library, same accurate DCT and upsampling; checked bit for bit in
    tests) in about half the time (docs/benchmarks.md). What it refuses (another format, a
    truncated or damaged JPEG that libjpeg can still partly recover) goes to ``cv2.imdecode``,
    which reads it as before.
    """
    if not data:
        return None
    try:
        return simplejpeg.decode_jpeg(data, colorspace=channels)
    except ValueError:
        pass
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None or channels == "BGR":
        return image
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def fit_image(
    image: np.ndarray,
    *,
    size: tuple[int, int] = IMAGE_SIZE,
    fit: str = "squash",
    roi_px: Sequence[int] | None = None,
) -> np.ndarray:
    """A decoded camera frame (H x W x 3, uint8) brought to ``size`` = (height, width).

    ``roi_px`` (``[x, y, width, height]``, clipped to the frame): the frame is first cut to
    that region, where the grasped cup sits, so the liquid spans more of the stored pixels.
    ``crop``: the largest centred window with the target's aspect ratio (the central 480 x 480
    of a 640 x 480 frame), then resized. ``squash``: the whole frame resized, aspect ignored.
    Downscaling uses area averaging (``cv2.INTER_AREA``), upscaling bilinear. The labeler
    applies this before storing; an estimator fed raw camera frames must apply the same.
    """
    if fit not in IMAGE_FITS:
        raise ValueError(f"image fit {fit!r}, expected one of {', '.join(IMAGE_FITS)}")
    if roi_px is not None:
        x, y, rw, rh = clip_roi(roi_px, (image.shape[0], image.shape[1]))
        image = image[y : y + rh, x : x + rw]
    height, width = size
    h, w = image.shape[:2]
    if fit == "crop":
        if w * height > h * width:  # too wide: trim the sides
            cw = round(h * width / height)
            x0 = (w - cw) // 2
            image = image[:, x0 : x0 + cw]
        elif w * height < h * width:  # too tall: trim top and bottom
            ch = round(w * height / width)
            y0 = (h - ch) // 2
            image = image[y0 : y0 + ch]
    h, w = image.shape[:2]
    if (h, w) == (height, width):
        return np.ascontiguousarray(image)
    shrink = h >= height and w >= width
    return cv2.resize(
        image, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    )


@dataclass(slots=True)
class TrialEntry:
    trial_id: str
    file: str
    """Relative to the dataset root."""
    source_log: str
    sha256: str
    status: str
    """The log's status: complete, interrupted, truncated, recovered."""
    scenario: str
    n_pairs: int
    n_tactile: int
    n_unpaired: int
    n_filtered: int
    pairing_rate: float
    volume_source: str
    counts: dict[str, int] = field(default_factory=dict)
    """Per-trial accounting: ``tactile = pairs + unpaired + filtered`` (see docs/dataset.md)."""
    rig: str = ""
    container: str = ""
    sensor_id: str = ""
    """The tactile skin the trial was recorded with (its frames' ``sensor_id``; several, comma
    separated, if the skin was swapped mid-log); "" in datasets from before it was kept."""
    batch_index: int | None = None
    max_volume_ml: float = MAX_VOLUME_ML
    format_version: str = ""
    note: str = ""
    """Why a value is less certain: truncation, a ground truth that could not be rescaled, no
    pre-contact baseline, duplicated tactile messages."""
    image_roi_px: list[int] | None = None
    """``[x, y, width, height]`` the camera frames were cut to before fitting (the log's
    ``camera_roi_px``), or None: the whole frame."""


@dataclass(slots=True)
class Manifest:
    dataset_version: str = DATASET_VERSION
    format_version: str = ""
    """The trial log format version the sources were written in."""
    label_rule: str = "class k holds (10k, 10(k+1)] ml; class 0 holds [0, 10] ml"
    bin_width_ml: float = BIN_WIDTH_ML
    max_volume_ml: float = MAX_VOLUME_ML
    n_classes: int = 15
    image_size: tuple[int, int] = (256, 256)
    """(height, width) of the stored JPEGs."""
    tolerance_ms: float = 50.0
    filters: dict[str, Any] = field(default_factory=dict)
    trials: list[TrialEntry] = field(default_factory=list)
    tactile_mean: list[float] = field(default_factory=list)
    tactile_std: list[float] = field(default_factory=list)
    """Per channel over every pair of the dataset, population (ddof 0), microtesla."""
    n_pairs: int = 0
    image_fit: str = "squash"
    """See :func:`fit_image`."""
    jpeg_quality: int = JPEG_QUALITY
    tactile_channels: list[str] = field(default_factory=lambda: list(CHANNEL_NAMES))
    counts: dict[str, int] = field(default_factory=dict)
    """The per-trial ``counts`` summed over the dataset."""
    image_roi: str = "none"
    """``log`` (frames cut to each log's ``camera_roi_px``) or ``none`` (the whole frame)."""
    image_roi_px: list[int] | None = None
    """The region every trial's frames were cut to, or None: the whole frame, or trials that
    disagree (then ``vt-label`` reports it). An estimator cuts raw frames to it, then fits them."""
    grip_window_s: float = 0.0
    """``grip_force_n`` is the mean of the gripper's readings over this many seconds up to the
    tactile frame (:mod:`schemas.grip`); 0: the newest reading (every dataset before 1.2)."""
    tactile_tared_mean: list[float] = field(default_factory=list)
    tactile_tared_std: list[float] = field(default_factory=list)
    """As ``tactile_mean``/``tactile_std`` for the tared input ``tactile_ut -
    tactile_baseline_ut``, over the pairs of the trials that have a baseline (empty: none)."""

    @property
    def sensor_ids(self) -> list[str]:
        """The skins the dataset's trials were recorded with, sorted (see
        :attr:`TrialEntry.sensor_id`)."""
        return sorted({s for t in self.trials for s in t.sensor_id.split(",") if s})

    @property
    def has_images(self) -> bool:
        """Every row has its camera frame; False where some or all rows have none (trials
        recorded without a camera, ``counts["no_image"]``): only tactile models train on it."""
        return self.counts.get("no_image", 0) == 0

    @property
    def trials_without_images(self) -> list[str]:
        """The trials whose rows have no image, in manifest order."""
        return [t.trial_id for t in self.trials if t.counts.get("no_image", 0) > 0]

    def to_json(self) -> str:
        out = asdict(self)
        out["sensor_ids"] = self.sensor_ids
        out["has_images"] = self.has_images
        return json.dumps(out, indent=2, sort_keys=True) + "\n"

    @classmethod
    def from_json(cls, text: str, *, source: object = "manifest") -> Manifest:
        try:
            raw = json.loads(text)
            if raw.get("dataset_version", "").split(".")[0] != DATASET_VERSION.split(".")[0]:
                raise DatasetError(
                    f"{source}: dataset version {raw.get('dataset_version')!r}, "
                    f"this software reads {DATASET_VERSION}"
                )
            raw["trials"] = [TrialEntry(**_known(TrialEntry, t)) for t in raw.get("trials", [])]
            raw["image_size"] = tuple(raw.get("image_size", (256, 256)))
            return cls(**_known(cls, raw))
        except DatasetError:
            raise
        except (ValueError, TypeError, KeyError, AttributeError) as exc:
            raise DatasetError(f"{source}: not a vt-liquid manifest ({exc})") from None


def _known(cls: type, raw: dict[str, Any]) -> dict[str, Any]:
    """The fields of ``raw`` that ``cls`` has: a newer minor version's additions are ignored."""
    names = {f.name for f in fields(cls)}
    return {k: v for k, v in raw.items() if k in names}


MAX_MANIFEST_BYTES: Final = 256 * 1024 * 1024
"""A manifest is a few hundred bytes per trial; a larger file is not one."""


def read_manifest_bytes(dataset: Path) -> bytes:
    """The bytes of ``DATASET/manifest.json``: a regular file (not a FIFO, a device or a
    directory), at most :data:`MAX_MANIFEST_BYTES`, read once."""
    path = Path(dataset) / MANIFEST_NAME
    if not path.exists() and not path.is_symlink():
        raise DatasetError(f"{dataset}: no {MANIFEST_NAME} (is this a vt-label output folder?)")
    try:
        return read_regular(path, limit=MAX_MANIFEST_BYTES, what="dataset manifest")
    except FileReadError as exc:
        raise DatasetError(str(exc)) from None


def manifest_from_bytes(raw: bytes, *, source: object) -> Manifest:
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{source}: not a vt-liquid manifest (not UTF-8: {exc})") from None
    return Manifest.from_json(text, source=source)


def read_manifest(dataset: Path) -> Manifest:
    return manifest_from_bytes(read_manifest_bytes(dataset), source=Path(dataset) / MANIFEST_NAME)


def has_commands(paths: Sequence[Path]) -> bool:
    """Every file of ``paths`` has the :data:`COMMAND_COLUMNS` (a dataset of 1.4 or later)."""
    for path in paths:
        try:
            names = pq.read_schema(path).names
        except (pa.ArrowInvalid, OSError) as exc:
            raise DatasetError(f"{path}: not a Parquet file ({exc})") from None
        if not set(COMMAND_COLUMNS) <= set(names):
            return False
    return True


def trial_files(dataset: Path, manifest: Manifest) -> list[Path]:
    """The Parquet files the manifest lists, checked to exist."""
    out = []
    for entry in manifest.trials:
        path = Path(dataset) / entry.file
        if not path.exists() and not path.is_symlink():
            raise DatasetError(f"{dataset}: manifest lists {entry.file}, which is missing")
        if not path.is_file():
            raise DatasetError(
                f"{dataset}: manifest lists {entry.file}, which is not a regular file"
            )
        out.append(path)
    return out
