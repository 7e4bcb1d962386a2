"""The one configuration of ``vt-label``: alignment tolerance, filters, image encoding."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from typing import Any, Final

from labeling.contract import DATASET_VERSION, IMAGE_FITS, IMAGE_ROIS, IMAGE_SIZE, JPEG_QUALITY
from schemas.errors import ConfigError
from schemas.events import FLAG_KINDS, SETTLE_S
from schemas.grip import GRIP_WINDOW_S, MAX_GRIP_WINDOW_S, check_window
from schemas.settings import setting

LABELER_VERSION: Final = "3"
"""Bumped whenever the bytes a trial file holds change for the same log and config, so that
an incremental run relabels instead of keeping files written by older code."""

EVENT_MODES: Final = ("mark", "exclude")


@dataclass(frozen=True, slots=True)
class LabelConfig:
    """Every setting of ``vt-label``; the options are generated from the fields."""

    tolerance_ms: float = setting(50.0, metavar="MS", unit="ms")
    """A tactile frame pairs with the nearest camera frame at most this far away in log time."""
    settle_s: float = setting(SETTLE_S, metavar="S", unit="s")
    """The stable part of a grasp starts this long after the first hold/fill phase begins."""
    event_window_s: float = setting(0.5, metavar="S", unit="s")
    """Pairs within this many seconds of a slip or deformation event are flagged."""
    grip_window_s: float = setting(GRIP_WINDOW_S, metavar="S", unit="s")
    """A pair's ``grip_force_n`` is the mean of the gripper's readings logged in the last S
    seconds before its tactile frame (0: the newest reading; docs/dataset.md)."""
    events: str = setting("mark", choices=EVENT_MODES)
    """"mark": flagged pairs stay, named in ``flags``; "exclude": they are left out."""
    max_volume_ml: float | None = setting(
        None,
        metavar="ML",
        unit="ml",
        help="labelled range for the class count (default: the trials' metadata)",
    )
    """Labelled range for the class count; None: each trial's own metadata."""
    image_size: tuple[int, int] = setting(IMAGE_SIZE, cli=False)
    """(height, width) of the stored JPEGs."""
    image_fit: str = setting("squash", choices=IMAGE_FITS)
    """"squash" (whole frame resized, aspect ignored) or "crop" (centred square, resized)."""
    image_roi: str = setting("log", choices=IMAGE_ROIS)
    """"log": cut each frame to the log's ``camera_roi_px`` (where the grasped cup sits) before
    fitting it, when the log has one; "none": always the whole frame (the paper's dataset)."""
    jpeg_quality: int = setting(JPEG_QUALITY, cli=False)
    jobs: int = setting(1, flags=("-j",), metavar="N")
    """Worker processes, one log each at a time (does not change the output)."""
    prune: bool = setting(
        False,
        help="remove the dataset's trials whose logs are not among the inputs (default off: they stay)",
    )
    """Remove the trial files no input of the run produced; without it they stay in the
    dataset (does not change the output of the trials labeled)."""
    row_group_rows: int = setting(256, cli=False)
    """Rows per Parquet row group (fixed, so the bytes do not depend on the machine)."""

    def validate(self) -> LabelConfig:
        if not 0 < self.tolerance_ms <= 1000:
            raise ConfigError(
                f"--tolerance-ms {self.tolerance_ms}: give a tolerance in (0, 1000] ms "
                "(the camera runs at 30 Hz: 17 ms is half a frame)"
            )
        if not 0 <= self.settle_s <= 60:
            raise ConfigError(f"--settle-s {self.settle_s}: give 0 to 60 s")
        if not 0 <= self.event_window_s <= 60:
            raise ConfigError(f"--event-window-s {self.event_window_s}: give 0 to 60 s")
        try:
            check_window(self.grip_window_s)
        except ValueError:
            raise ConfigError(
                f"--grip-window-s {self.grip_window_s}: give 0 to {MAX_GRIP_WINDOW_S:g} s"
            ) from None
        if self.events not in EVENT_MODES:
            raise ConfigError(f"--events {self.events!r}: use one of {', '.join(EVENT_MODES)}")
        if self.max_volume_ml is not None and not 0 < self.max_volume_ml <= 10_000:
            raise ConfigError(f"--max-volume-ml {self.max_volume_ml}: give a volume in (0, 10000]")
        if self.image_fit not in IMAGE_FITS:
            raise ConfigError(f"--image-fit {self.image_fit!r}: use one of {', '.join(IMAGE_FITS)}")
        if self.image_roi not in IMAGE_ROIS:
            raise ConfigError(f"--image-roi {self.image_roi!r}: use one of {', '.join(IMAGE_ROIS)}")
        if not all(16 <= s <= 2048 for s in self.image_size):
            raise ConfigError(f"image size {self.image_size}: each side 16 to 2048 px")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"JPEG quality {self.jpeg_quality}: give 1 to 100")
        if not 1 <= self.jobs <= 256:
            raise ConfigError(f"--jobs {self.jobs}: give 1 to 256 worker processes")
        if self.row_group_rows < 1:
            raise ConfigError(f"row group size {self.row_group_rows}: give at least 1 row")
        return self

    @property
    def tolerance_ns(self) -> int:
        return round(self.tolerance_ms * 1e6)

    @property
    def settle_ns(self) -> int:
        return round(self.settle_s * 1e9)

    @property
    def event_window_ns(self) -> int:
        return round(self.event_window_s * 1e9)

    def output_key(self) -> str:
        """A digest of everything that decides a trial file's bytes (not ``jobs``, ``prune``)."""
        fields = asdict(self)
        fields.pop("jobs")
        fields.pop("prune")
        fields["dataset_version"] = DATASET_VERSION
        fields["labeler_version"] = LABELER_VERSION
        text = json.dumps(fields, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def filters(self) -> dict[str, Any]:
        """The filter rules, as the manifest records them."""
        return {
            "stable": "from settle_s after the first hold or fill phase starts to the release "
            "phase (or a fault, an interrupt, the end of the log); only hold/fill phases",
            "settle_s": self.settle_s,
            "events": self.events,
            "event_window_s": self.event_window_s,
            "event_kinds": list(FLAG_KINDS),
        }
