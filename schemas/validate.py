"""Validating a log against the format: what ``vt-check`` reports.

Two kinds of log are ours: a recorded trial (``vt-record``, ``vt-fill``: the required streams)
and an estimate log (``vt-replay --out``: only ``/estimate/volume``, with the replayed trial's
metadata), whose estimates are checked instead of a trial's streams. :func:`check_log` never
raises for a bad file: an unreadable one gives a report with ``readable = False`` and the typed
error's one-line message.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from schemas.errors import ConfigError, LogError
from schemas.log import TrialLog, open_log
from schemas.tactile import N_CHANNELS
from schemas.topics import CAMERA, ESTIMATE, REQUIRED_TOPICS, TACTILE, TOPICS

LogKind = Literal["trial", "estimates"]

RATE_TOLERANCE = 0.2
"""A topic's mean rate may differ from nominal by this fraction."""
GAP_FACTOR = 5.0
"""A gap longer than this many nominal periods (and at least ``MIN_GAP_S``) is reported."""
MIN_GAP_S = 0.5


@dataclass(slots=True)
class CheckReport:
    path: Path
    readable: bool = True
    needs_recovery: bool = False
    status: str = ""
    problems: list[str] = field(default_factory=list)
    summary: str = ""
    kind: LogKind = "trial"
    counts: dict[str, int] = field(default_factory=dict)
    """Messages per topic (``vt-check -v`` prints them)."""
    log_s: float = 0.0
    """The log's span in log time, s (first to last message)."""

    @property
    def ok(self) -> bool:
        return self.readable and not self.problems

    def lines(self, *, verbose: bool = False) -> list[str]:
        """The file's verdict, then one line per problem; ``verbose``: then its topics."""
        if not self.readable:
            return [f"{self.path}: UNREADABLE: {self.problems[0]}"]
        head = f"{self.path}: {'ok' if self.ok else 'PROBLEMS'} ({self.summary})"
        topics = [f"    {t}: {n} messages" for t, n in sorted(self.counts.items())]
        return [head] + [f"  - {p}" for p in self.problems] + (topics if verbose else [])


def logs_in_folder(folder: Path) -> list[Path]:
    """The log files under ``folder``: every ``*.mcap`` file, recursively, in name order,
    leaving out hidden names (a recording's ``.NAME.partial``, a hidden folder). The folder rule
    of every command that takes folders of logs (vt-check, vt-label)."""
    return [
        p
        for p in sorted(folder.rglob("*.mcap"))
        if p.is_file() and not any(x.startswith(".") for x in p.relative_to(folder).parts)
    ]


def find_logs(inputs: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """The logs named, a folder giving every ``*.mcap`` under it (recursively, in name order,
    leaving out hidden names such as a recording's ``.NAME.partial``, as ``vt-label`` does).
    A path named ``*.mcap`` is a log whatever it is (a folder so named is reported as not a
    regular file). Raises :class:`ConfigError` for a path that does not exist or a folder
    without logs."""
    found: list[Path] = []
    for item in inputs:
        path = Path(item)
        if path.is_dir() and path.suffix != ".mcap":
            logs = logs_in_folder(path)
            if not logs:
                raise ConfigError(f"{path}: no logs (*.mcap) in this folder")
            found.extend(logs)
        elif path.exists() or path.is_symlink():
            found.append(path)
        else:
            raise ConfigError(f"{path}: no such file or folder")
    return found


def log_kind(log: TrialLog) -> LogKind:
    """``estimates`` for a log holding only model estimates (``vt-replay --out``)."""
    return "estimates" if set(log.channels) == {ESTIMATE} else "trial"


def check_log(path: str | os.PathLike[str]) -> CheckReport:
    """Validate one log: structure, required topics, schemas, time order, rates, gaps, tactile
    values, metadata. A truncated log is read as far as it goes and reported as needing
    ``vt-recover``."""
    report = CheckReport(Path(path))
    try:
        log = open_log(path, allow_truncated=True)
    except LogError as exc:
        report.readable = False
        report.problems.append(exc.detail)
        return report
    report.status = log.status
    problems = report.problems
    if log.truncation is not None:
        report.needs_recovery = True
        problems.append(f"{log.truncation.detail}; run vt-recover")
    elif log.outcome is None:
        report.needs_recovery = True
        problems.append("no outcome record (the recording did not close); run vt-recover")
    elif log.status != "complete":
        problems.append(
            f"trial status {log.status}" + (f": {log.outcome.reason}" if log.outcome.reason else "")
        )
    report.kind = log_kind(log)
    try:
        _check_metadata(log, problems)
        if report.kind == "estimates":
            _check_estimates(log, problems)
        else:
            _check_topics(log, problems)
        _check_times(log, problems)
        _check_tactile(log, problems)
    except LogError as exc:  # a payload that does not decode with its schema
        problems.append(exc.detail)
    report.counts = counts = log.counts()
    report.log_s = duration_s = (log.end_time_ns - log.start_time_ns) / 1e9
    what = "estimates of trial" if report.kind == "estimates" else "trial"
    report.summary = (
        f"{what} {log.metadata.trial_id}, {log.status}, {duration_s:.1f} s of log time, "
        f"{sum(counts.values())} messages on {len(counts)} topics"
    )
    return report


def _check_metadata(log: TrialLog, problems: list[str]) -> None:
    meta = log.metadata
    if not meta.trial_id:
        problems.append("metadata: empty trial_id")
    if meta.rig not in ("sim", "hardware"):
        problems.append(f"metadata: rig {meta.rig!r} is neither 'sim' nor 'hardware'")
    if meta.scenario not in ("static", "fill"):
        problems.append(f"metadata: scenario {meta.scenario!r} is neither 'static' nor 'fill'")


def _check_topics(log: TrialLog, problems: list[str]) -> None:
    counts = log.counts()
    camera = log.metadata.rig_config.get("camera", {})
    camera_free = isinstance(camera, dict) and camera.get("enabled") is False
    for topic in REQUIRED_TOPICS:
        if topic == CAMERA and camera_free:
            if counts.get(topic, 0):
                problems.append(f"{topic}: frames in a log whose rig config says camera-free")
            continue
        if topic not in log.channels:
            problems.append(f"required topic {topic} missing")
        elif counts.get(topic, 0) == 0:
            problems.append(f"required topic {topic} has no messages")
    for topic in log.channels:
        if topic not in TOPICS:
            problems.append(f"topic {topic} is not in the registry (ignored by our tools)")


def _check_times(log: TrialLog, problems: list[str]) -> None:
    for topic, times in log.file_order_times.items():
        back = sum(1 for a, b in itertools.pairwise(times) if b < a)
        if back:
            problems.append(f"{topic}: log time goes backwards {back} times")
        nominal = TOPICS[topic].rate_hz if topic in TOPICS else 0.0
        if nominal <= 0 or len(times) < 3:
            continue
        ordered = sorted(times)
        span_s = (ordered[-1] - ordered[0]) / 1e9
        if span_s <= 0:
            problems.append(f"{topic}: {len(times)} messages all at one instant")
            continue
        rate = (len(times) - 1) / span_s
        if abs(rate - nominal) > RATE_TOLERANCE * nominal:
            problems.append(f"{topic}: mean rate {rate:.1f} Hz, nominal {nominal:g} Hz")
        limit_s = max(GAP_FACTOR / nominal, MIN_GAP_S)
        gaps = [(b - a) / 1e9 for a, b in itertools.pairwise(ordered) if (b - a) / 1e9 > limit_s]
        if gaps:
            problems.append(
                f"{topic}: {len(gaps)} gaps over {limit_s:.2f} s (longest {max(gaps):.2f} s)"
            )


def _check_tactile(log: TrialLog, problems: list[str]) -> None:
    bad_len = bad_value = 0
    for m in log.messages([TACTILE]):
        values = m.message.flux_ut
        if len(values) != N_CHANNELS:
            bad_len += 1
        elif not all(math.isfinite(v) for v in values):
            bad_value += 1
    if bad_len:
        problems.append(f"{TACTILE}: {bad_len} frames without exactly {N_CHANNELS} values")
    if bad_value:
        problems.append(f"{TACTILE}: {bad_value} frames with non-finite values")


def _check_estimates(log: TrialLog, problems: list[str]) -> None:
    """An estimate log's own content: estimates there are, each with a finite volume, class
    probabilities that sum to 1 (when the model has a classification head), a model id, a
    non-negative latency, and input times that never go back."""
    bad_volume = bad_probs = no_model = bad_latency = back = n = 0
    last_input_ns = None
    for m in log.messages([ESTIMATE]):
        e = m.message
        n += 1
        bad_volume += not math.isfinite(e.volume_ml)
        probs = list(e.class_probabilities)
        bad_probs += bool(probs) and not (
            all(math.isfinite(p) and p >= 0 for p in probs) and abs(sum(probs) - 1.0) < 1e-3
        )
        no_model += not e.model_id
        bad_latency += e.latency_ns < 0
        back += last_input_ns is not None and e.input_time_ns < last_input_ns
        last_input_ns = e.input_time_ns
    found = (
        (bad_volume, "with a non-finite volume"),
        (bad_probs, "whose class probabilities do not sum to 1"),
        (no_model, "without a model id"),
        (bad_latency, "with a negative latency"),
        (back, "whose input time goes back"),
    )
    if n == 0:
        problems.append(f"{ESTIMATE}: an estimate log without estimates")
    for count, what in found:
        if count:
            problems.append(f"{ESTIMATE}: {count} estimates {what}")
