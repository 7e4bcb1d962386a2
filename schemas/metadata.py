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


MAX_VOLUME_ML: Final = 150.0
"""The labelled volume range of the paper's container, ml (0 to this); every trial's
``max_volume_ml`` unless its rig says otherwise, and the protocol's safety limit."""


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
    max_volume_ml: float = MAX_VOLUME_ML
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
        """Parse a ``vt_liquid.trial`` record. Raises :class:`MetadataError` (one line naming
        the key) for a value of the wrong type or shape: a damaged record is refused, never
        read as something else."""
        kwargs: dict[str, Any] = {}
        for f in fields(cls):
            if f.name not in record:
                continue
            raw = _text(record, f.name)
            kind = str(f.type)
            if kind.startswith("dict"):
                value = _json(raw, f.name, dict)
                if f.name == "seeds":
                    _ints(value, f.name)
                kwargs[f.name] = value
            elif kind.startswith("list"):
                # a list; what its values mean is for its reader to check (the labeler says
                # how to label a log whose camera region is unusable)
                kwargs[f.name] = _json(raw, f.name, list)
            elif kind.startswith("float"):
                kwargs[f.name] = _float(raw, f.name)
            elif kind.startswith("int"):
                kwargs[f.name] = _int(raw, f.name)
            else:
                kwargs[f.name] = raw
        if "trial_id" not in kwargs or "rig" not in kwargs:
            missing = [k for k in ("trial_id", "rig") if k not in kwargs]
            raise MetadataError(f"no {' or '.join(missing)}")
        return cls(**kwargs)


class MetadataError(ValueError):
    """A metadata record's value does not parse as its field's type (a damaged record)."""


def _text(record: dict[str, str], key: str) -> str:
    value = record[key]
    if not isinstance(value, str):
        raise MetadataError(f"{key} is a {type(value).__name__}, not a string")
    return value


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _json(raw: str, key: str, kind: type) -> Any:
    try:
        value = json.loads(raw)
    except (ValueError, RecursionError) as exc:
        raise MetadataError(f"{key} is not JSON ({exc})") from None
    if not isinstance(value, kind):
        raise MetadataError(
            f"{key} is a JSON {type(value).__name__}, not a {'object' if kind is dict else 'list'}"
        )
    return value


def _ints(value: dict[str, Any], key: str) -> None:
    bad = [k for k, v in value.items() if not _is_int(v)]
    if bad:
        raise MetadataError(f"{key}[{bad[0]!r}] is {value[bad[0]]!r}, not an integer")


def _float(raw: str, key: str) -> float:
    try:
        return float(raw)
    except ValueError:
        raise MetadataError(f"{key} {raw[:40]!r} is not a number") from None


def _int(raw: str, key: str) -> int:
    try:
        return int(raw)
    except ValueError:
        raise MetadataError(f"{key} {raw[:40]!r} is not an integer") from None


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
        """Parse a ``vt_liquid.outcome`` record. Raises :class:`MetadataError` (one line naming
        the key) for a damaged one: no ``status``, a status that is not one of
        :data:`STATUSES`, a number that does not parse, counts that are not an object of
        non-negative integers."""
        out = cls()
        if "status" not in record:
            raise MetadataError("no status")
        status = _text(record, "status")
        if status not in STATUSES:
            raise MetadataError(f"status {status[:40]!r} is not one of {', '.join(STATUSES)}")
        out.status = status  # type: ignore[assignment]
        out.reason = _text(record, "reason") if "reason" in record else ""
        if "final_measured_volume_ml" in record:
            out.final_measured_volume_ml = _float(
                _text(record, "final_measured_volume_ml"), "final_measured_volume_ml"
            )
        if "end_time_ns" in record:
            out.end_time_ns = _int(_text(record, "end_time_ns"), "end_time_ns")
        for name in ("counts", "drops", "events"):
            if name in record:
                value = _json(_text(record, name), name, dict)
                _ints(value, name)
                negative = [k for k, v in value.items() if v < 0]
                if negative:
                    raise MetadataError(f"{name}[{negative[0]!r}] is negative")
                setattr(out, name, value)
        return out
