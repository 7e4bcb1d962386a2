"""Trial metadata, stored as MCAP metadata records.

Two records, so that a log cut short by a crash still describes itself:

- ``vt_liquid.trial`` is written before the first message: who, what, how (trial id, rig, container,
  the pre-measured volume, seeds, software and format version, the rig config).
- ``vt_liquid.outcome`` is written when the trial closes: how it ended (status, final measured
  volume, per-stream counts and drops). A log without it was cut short.

``vt-recover`` adds ``vt_liquid.recovery`` (what was kept). MCAP metadata values are strings:
numbers are written with ``repr`` and read back with ``float``/``int``; absent values are omitted.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Final, Literal

from schemas.topics import FORMAT_VERSION

TRIAL_RECORD: Final = "vt_liquid.trial"
OUTCOME_RECORD: Final = "vt_liquid.outcome"
RECOVERY_RECORD: Final = "vt_liquid.recovery"

Scenario = Literal["static", "fill"]
Status = Literal["complete", "interrupted", "incomplete", "recovered", "truncated"]
STATUSES: Final = ("complete", "interrupted", "incomplete", "recovered", "truncated")


def _software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("vt-liquid")
    except PackageNotFoundError:
        return "0+unknown"


@dataclass(slots=True)
class TrialMetadata:
    """What is known when a trial starts."""

    trial_id: str
    rig: str
    """"sim" or "hardware" (the rig kind), then free detail in ``rig_name``."""
    scenario: Scenario = "static"
    rig_name: str = ""
    container: str = ""
    premeasured_volume_ml: float | None = None
    """Volume in the cup before the trial, weighed (hardware) or set (simulator)."""
    target_volume_ml: float | None = None
    """Fill trials: the volume the pump should stop at."""
    max_volume_ml: float = 150.0
    """The labelled range; the 10 ml class count derives from it."""
    seed: int | None = None
    seeds: dict[str, int] = field(default_factory=dict)
    """Named sub-seeds (physics, camera nuisances, ...), for exact reproduction."""
    batch_index: int | None = None
    started_at: str = ""
    """Wall-clock start, ISO 8601 UTC (log times are monotonic from here)."""
    start_time_ns: int = 0
    """Log time of trial start, ns."""
    software_version: str = field(default_factory=_software_version)
    format_version: str = FORMAT_VERSION
    rig_config: dict[str, Any] = field(default_factory=dict)
    """The resolved rig config (devices, nuisances), as JSON."""
    camera_roi_px: list[int] | None = None
    """``[x, y, width, height]`` of the camera frame where the grasped cup sits (the camera rides
    on the arm, so the region is fixed per rig); the labeler crops to it before resizing."""
    notes: str = ""

    def to_record(self) -> dict[str, str]:
        out: dict[str, str] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None:
                continue
            if isinstance(value, dict | list):
                out[f.name] = json.dumps(value, sort_keys=True)
            else:
                out[f.name] = str(value)
        return out

    @classmethod
    def from_record(cls, record: dict[str, str]) -> TrialMetadata:
        kwargs: dict[str, Any] = {}
        for f in fields(cls):
            if f.name not in record:
                continue
            raw = record[f.name]
            kind = str(f.type)
            if "dict" in kind or "list" in kind:
                kwargs[f.name] = json.loads(raw)
            elif "float" in kind:
                kwargs[f.name] = float(raw)
            elif "int" in kind:
                kwargs[f.name] = int(raw)
            else:
                kwargs[f.name] = raw
        return cls(**kwargs)


@dataclass(slots=True)
class TrialOutcome:
    """How a trial ended; written when the log closes."""

    status: Status = "complete"
    reason: str = ""
    final_measured_volume_ml: float | None = None
    """Volume after the trial, weighed (hardware) or exact (simulator)."""
    end_time_ns: int = 0
    counts: dict[str, int] = field(default_factory=dict)
    """Messages written per topic."""
    drops: dict[str, int] = field(default_factory=dict)
    """Samples lost per stream (full queues, bad serial frames)."""
    events: dict[str, int] = field(default_factory=dict)
    """Counts of notable events (slips, deformation)."""

    def to_record(self) -> dict[str, str]:
        out: dict[str, str] = {}
        for key, value in asdict(self).items():
            if value is None:
                continue
            out[key] = json.dumps(value, sort_keys=True) if isinstance(value, dict) else str(value)
        return out

    @classmethod
    def from_record(cls, record: dict[str, str]) -> TrialOutcome:
        out = cls()
        if "status" in record:
            out.status = record["status"]  # type: ignore[assignment]
        out.reason = record.get("reason", "")
        if "final_measured_volume_ml" in record:
            out.final_measured_volume_ml = float(record["final_measured_volume_ml"])
        out.end_time_ns = int(record.get("end_time_ns", "0"))
        for name in ("counts", "drops", "events"):
            if name in record:
                setattr(out, name, json.loads(record[name]))
        return out
