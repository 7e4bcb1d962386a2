"""Datasets as an older labeler left them, for the tests that a current reader still reads them
(and a current vt-label relabels them in place)."""

from __future__ import annotations

import json
from pathlib import Path

FIELDS_AFTER_1_0 = ("image_roi", "image_roi_px", "tactile_tared_mean", "tactile_tared_std")
"""The manifest fields the 1.0 labeler did not write: the camera region and tared statistics."""


def manifest_as_1_0(dataset: Path, **entry: object) -> None:
    """Rewrite ``dataset``'s manifest as the 1.0 labeler wrote it: ``dataset_version`` "1.0",
    none of :data:`FIELDS_AFTER_1_0`, no per-trial camera region; every trial entry also gets
    the fields in ``entry`` (e.g. ``counts={}``: the 1.0 entries had no message counts)."""
    path = dataset / "manifest.json"
    raw = json.loads(path.read_text())
    raw["dataset_version"] = "1.0"
    for name in FIELDS_AFTER_1_0:
        raw.pop(name)
    for trial in raw["trials"]:
        trial.pop("image_roi_px")
        trial.update(entry)
    path.write_text(json.dumps(raw))
