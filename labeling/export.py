"""Labeling a set of logs into a dataset folder: incremental, parallel, crash-safe.

A run has two passes over the inputs (sorted by resolved path):

1. hash every log (in the worker processes); a log whose sha256 and config digest match the
   footer of a trial file already in the dataset is *unchanged* and is not read again;
2. label the others, one log per task; each worker writes its trial file under a temporary
   name and the parent renames it into place as it arrives, so a killed run keeps every trial
   it finished and the next run skips them. The first change to the trial files removes the
   manifest; the new one is written at the end, so a manifest always matches the files.

Two logs with the same trial id: the one whose path sorts first is kept, the other reported.
Trial files that no input produced (their logs are not among this run's inputs) stay, and stay
in the manifest, unless ``LabelConfig.prune`` removes them; one labeled with other settings cannot be
described by this run's manifest, so it stays on disk, is left out of the manifest and
reported. The manifest is rebuilt from the footers of the files kept, in trial id order: it
holds nothing about the run itself (no times, no counts of what was skipped), so a run, a
rerun, and a killed run followed by a rerun all give the same bytes.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import cv2

from labeling.card import write_card
from labeling.config import LabelConfig
from labeling.contract import MANIFEST_NAME, TRIALS_DIR, Manifest, n_classes, read_manifest
from labeling.inputs import discover_logs, locked, prepare_output
from labeling.stats import merge_all
from labeling.store import (
    Footer,
    fsync_dir,
    read_footer,
    remove_temp_files,
    sha256_of,
    write_text_atomic,
    write_trial_temp,
)
from labeling.trial import label_bytes
from schemas.cli import CountProgress
from schemas.errors import DatasetError, LogError
from schemas.files import FileReadError, read_regular
from schemas.metadata import MAX_VOLUME_ML


@dataclass(slots=True)
class RunReport:
    """What a run did, for the command's output (none of it goes into the dataset)."""

    manifest: Manifest
    labeled: list[str] = field(default_factory=list)
    """Trial ids labeled in this run."""
    unchanged: list[str] = field(default_factory=list)
    """Trial ids kept from an earlier run (same log bytes, same config)."""
    problems: list[str] = field(default_factory=list)
    """One line per log that could not be used, and per dataset-wide inconsistency."""
    notes: list[str] = field(default_factory=list)
    """One line per trial labeled with less certainty (truncated, not rescaled)."""
    kept: list[str] = field(default_factory=list)
    """Trial ids kept from an earlier run whose logs are not among this run's inputs."""
    removed: list[str] = field(default_factory=list)
    """Trial files removed (``prune``) because no input produced them."""


@dataclass(frozen=True, slots=True)
class _Hashed:
    index: int
    path: Path
    sha256: str = ""
    error: str = ""


@dataclass(frozen=True, slots=True)
class _Labeled:
    index: int
    path: Path
    footer: Footer | None = None
    temp: Path | None = None
    error: str = ""


@dataclass(slots=True)
class _KeptLog:
    index: int
    path: Path
    footer: Footer
    fresh: bool
    """Labeled in this run (False: kept from an earlier one)."""
    source_log: str | None = None
    """The manifest's ``source_log`` of a trial whose log is not among the inputs (None: the
    path of ``path`` relative to the dataset)."""


# -- worker tasks (top level: they run in spawned processes) ------------------------------------


def _hash_task(index: int, path: Path) -> _Hashed:
    try:
        return _Hashed(index, path, sha256_of(read_regular(path, what="trial log")))
    except FileReadError as exc:  # not a regular file (a FIFO, a device), or unreadable
        return _Hashed(index, path, error=str(exc))


def _label_task(index: int, path: Path, out: Path, config: LabelConfig) -> _Labeled:
    try:
        data = read_regular(path, what="trial log")
    except FileReadError as exc:
        return _Labeled(index, path, error=str(exc))
    sha = sha256_of(data)
    try:
        result = label_bytes(data, path=path, sha256=sha, config=config)
    except LogError as exc:
        return _Labeled(index, path, error=str(exc))
    footer = Footer(result.entry, result.stats, config.output_key(), result.tared_stats)
    temp = write_trial_temp(
        result.table, footer, out / result.entry.file, row_group_rows=config.row_group_rows
    )
    return _Labeled(index, path, footer, temp)


def _worker_init() -> None:
    # Ctrl-C reaches the whole process group: the parent stops the run, workers stay quiet.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # One log per worker already fills the cores; OpenCV's own threads would oversubscribe.
    cv2.setNumThreads(1)


def _executor(jobs: int) -> Executor | None:
    if jobs == 1:
        return None
    # spawn, not fork: forking a process with polars' thread pool running can deadlock.
    return ProcessPoolExecutor(
        max_workers=jobs, mp_context=get_context("spawn"), initializer=_worker_init
    )


def _results(
    executor: Executor | None, fn: Callable[..., Any], tasks: Sequence[tuple[Any, ...]]
) -> Iterator[Any]:
    """Results in completion order; without an executor, one by one in this process."""
    if executor is None:
        for args in tasks:
            yield fn(*args)
        return
    futures = [executor.submit(fn, *args) for args in tasks]
    for future in as_completed(futures):
        yield future.result()


# -- the run ------------------------------------------------------------------------------------


class _Files:
    """Changes to the dataset's trial files. The first change removes the manifest, so that a
    run stopped half-way never leaves a manifest describing files it no longer matches."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self._manifest_gone = False

    def _invalidate(self) -> None:
        if not self._manifest_gone:
            with contextlib.suppress(FileNotFoundError):
                (self.out / MANIFEST_NAME).unlink()
            self._manifest_gone = True

    def put(self, temp: Path, name: str) -> None:
        self._invalidate()
        os.replace(temp, self.out / name)

    def remove(self, name: str) -> None:
        self._invalidate()
        (self.out / name).unlink()


class LabelProgress(CountProgress):
    """``[n/N]`` and the rate and time left of a labeling run, for its per-trial lines.

    ``N`` counts the logs that are labeled in this run (unchanged ones are not); the rate is
    pairs written per second since the first of them started, and the ETA extrapolates the
    seconds per finished trial (skipped logs count as finished: they took their time too).
    """

    def __init__(self, total: int, *, clock: Callable[[], float] = time.perf_counter) -> None:
        super().__init__(total, clock=clock)
        self.pairs = 0

    def finished(self, n_pairs: int = 0) -> None:
        super().finished()
        self.pairs += n_pairs

    def suffix(self) -> str:
        return f"{self.pairs / self.elapsed_s():.0f} pairs/s, {self.eta()}"


def _relative(path: Path, root: Path) -> str:
    return Path(os.path.relpath(path, root.resolve())).as_posix()


def _claim(kept: dict[str, _KeptLog], candidate: _KeptLog, report: RunReport) -> bool:
    """Record ``candidate`` under its file name unless a log sorted earlier holds it."""
    name = candidate.footer.entry.file
    holder = kept.get(name)
    if holder is None:
        kept[name] = candidate
        return True
    first, second = sorted((holder, candidate), key=lambda k: k.index)
    if first.footer.entry.sha256 == second.footer.entry.sha256:
        why = "the same log as"
    else:
        why = f"trial id {second.footer.entry.trial_id!r} is also the id of"
    report.problems.append(
        f"skipped {second.path}: {why} {first.path} (kept that one); trial ids must be unique "
        "in a dataset: label batches with overlapping ids into separate datasets"
    )
    kept[name] = first
    return first is candidate


def label_dataset(
    inputs: Sequence[str | os.PathLike[str]],
    *,
    out: Path,
    config: LabelConfig,
    on_trial: Callable[[str], None] | None = None,
) -> RunReport:
    """Label ``inputs`` into the dataset folder ``out``; see the module docstring.

    ``on_trial`` receives one line per trial as it is finished (for progress output).
    ``config.prune``: remove the trial files no input produced (default: keep them).
    Raises :class:`ConfigError` / :class:`OutputExistsError` / :class:`DatasetError` before any
    work for bad arguments; problems with single logs are collected in the report instead.
    """
    config.validate()
    logs = discover_logs(inputs, out=out)
    prepare_output(out)
    trials_dir = out / TRIALS_DIR
    with locked(out):
        remove_temp_files(out)
        remove_temp_files(trials_dir)
        return _run(logs, out=out, trials_dir=trials_dir, config=config, on_trial=on_trial)


def _run(
    logs: list[Path],
    *,
    out: Path,
    trials_dir: Path,
    config: LabelConfig,
    on_trial: Callable[[str], None] | None,
) -> RunReport:
    report = RunReport(Manifest())
    key = config.output_key()
    sources = _sources(out)
    existing: dict[str, Footer] = {}
    for path in sorted(trials_dir.glob("*.parquet")):
        footer = read_footer(path)
        if (
            footer is not None
            and footer.output_key == key
            and footer.entry.file == (f"{TRIALS_DIR}/{path.name}")
        ):
            existing.setdefault(footer.entry.sha256, footer)

    kept: dict[str, _KeptLog] = {}
    files = _Files(out)
    to_label: list[tuple[int, Path]] = []
    executor = _executor(config.jobs)
    try:
        hashed = sorted(
            _results(executor, _hash_task, list(enumerate(logs))), key=lambda h: h.index
        )
        for h in hashed:
            if h.error:
                report.problems.append(f"skipped {h.error}")
            elif h.sha256 in existing:
                _claim(kept, _KeptLog(h.index, h.path, existing[h.sha256], fresh=False), report)
            else:
                to_label.append((h.index, h.path))
        tasks = [(i, p, out, config) for i, p in to_label]
        progress = LabelProgress(len(tasks))
        for done in _results(executor, _label_task, tasks):
            _commit(done, kept, report, files=files, on_trial=on_trial, progress=progress)
    finally:
        if executor is not None:
            executor.shutdown(wait=True, cancel_futures=True)

    for k in sorted(kept.values(), key=lambda k: k.footer.entry.trial_id):
        (report.labeled if k.fresh else report.unchanged).append(k.footer.entry.trial_id)
        was, now = sources.get(k.footer.entry.file), _relative(k.path, out)
        if k.fresh and was and was != now:
            report.notes.append(
                f"{k.footer.entry.file}: labeled from {now}, which replaces the trial of the "
                f"same id labeled from {was}"
            )
    _others(
        kept,
        report,
        files=files,
        trials_dir=trials_dir,
        key=key,
        sources=sources,
        prune=config.prune,
    )
    report.manifest = _manifest(kept, out=out, config=config, report=report)
    write_text_atomic(out / MANIFEST_NAME, report.manifest.to_json())
    write_card(out, report.manifest)
    fsync_dir(trials_dir)
    fsync_dir(out)
    return report


def _sources(out: Path) -> dict[str, str]:
    """``{trial file: source_log}`` of the dataset's manifest ({} without one: a run was
    stopped, and trials kept from before it name no source)."""
    try:
        return {e.file: e.source_log for e in read_manifest(out).trials}
    except DatasetError:
        return {}


def _others(
    kept: dict[str, _KeptLog],
    report: RunReport,
    *,
    files: _Files,
    trials_dir: Path,
    key: str,
    sources: dict[str, str],
    prune: bool,
) -> None:
    """The trial files no input of this run produced: removed with ``prune``; else kept, in the
    manifest when they were labeled with this run's settings, and reported when not."""
    outside = []
    for path in sorted(trials_dir.glob("*.parquet")):
        name = f"{TRIALS_DIR}/{path.name}"
        if name in kept:
            continue
        if prune:
            files.remove(name)
            report.removed.append(name)
            continue
        footer = read_footer(path)
        if footer is None or footer.output_key != key or footer.entry.file != name:
            outside.append(name)
            continue
        kept[name] = _KeptLog(-1, path, footer, fresh=False, source_log=sources.get(name, ""))
        report.kept.append(footer.entry.trial_id)
    if outside:
        shown = ", ".join(outside[:3]) + (
            f", ... ({len(outside)} in all)" if len(outside) > 3 else ""
        )
        report.problems.append(
            f"left out of the manifest: {shown}: labeled with other settings (or by another "
            "version), and their logs are not among the inputs; label them again with their "
            "logs, or pass --prune to remove them"
        )


def _commit(
    done: _Labeled,
    kept: dict[str, _KeptLog],
    report: RunReport,
    *,
    files: _Files,
    on_trial: Callable[[str], None] | None,
    progress: LabelProgress,
) -> None:
    if done.error or done.footer is None or done.temp is None:
        progress.finished()
        report.problems.append(f"skipped {done.error or done.path}")
        return
    entry = done.footer.entry
    progress.finished(entry.n_pairs)
    if _claim(kept, _KeptLog(done.index, done.path, done.footer, fresh=True), report):
        files.put(done.temp, entry.file)
        if entry.note:
            report.notes.append(f"{done.path}: {entry.status}: {entry.note}")
        if on_trial is not None:
            pairing = (
                "no camera: tactile only"
                if entry.counts.get("no_image", 0)
                else f"{entry.pairing_rate:.0%} paired, {entry.n_unpaired} unpaired"
            )
            on_trial(
                f"{progress.prefix()} {entry.trial_id}: {entry.n_pairs} pairs ({entry.status}, "
                f"{pairing}, {entry.n_filtered} filtered, volume from {entry.volume_source}); "
                f"{progress.suffix()}"
            )
    else:
        done.temp.unlink()


def _manifest(
    kept: dict[str, _KeptLog], *, out: Path, config: LabelConfig, report: RunReport
) -> Manifest:
    chosen = sorted(kept.values(), key=lambda k: (k.footer.entry.trial_id, k.footer.entry.file))
    entries = []
    for k in chosen:
        entry = Footer.from_json(k.footer.to_json()).entry  # a copy
        entry.source_log = k.source_log if k.source_log is not None else _relative(k.path, out)
        entries.append(entry)
    max_volumes = sorted({e.max_volume_ml for e in entries})
    if len(max_volumes) > 1:
        report.problems.append(
            "trials disagree on the maximum volume ("
            + ", ".join(f"{v:g}" for v in max_volumes)
            + " ml): labels of the last class differ; pass --max-volume-ml"
        )
    max_volume_ml = (
        config.max_volume_ml
        if config.max_volume_ml is not None
        else (max_volumes[-1] if max_volumes else MAX_VOLUME_ML)
    )
    stats = merge_all(k.footer.stats for k in chosen)
    tared = merge_all(k.footer.tared_stats for k in chosen)
    rois = sorted({json.dumps(e.image_roi_px) for e in entries})
    if len(rois) > 1:
        report.problems.append(
            "trials were cut to different camera regions ("
            + ", ".join("whole frame" if r == "null" else r for r in rois)
            + "): a model cannot cut raw frames the same way for all of them; label them into "
            "separate datasets, or pass --image-roi none"
        )
    image_roi_px = json.loads(rois[0]) if len(rois) == 1 else None
    totals: dict[str, int] = {}
    for e in entries:
        for name, value in e.counts.items():
            totals[name] = totals.get(name, 0) + value
    if entries and not any(e.n_pairs for e in entries):
        report.problems.append(_no_rows(totals, len(entries), config))
    versions = sorted(
        {e.format_version for e in entries if e.format_version},
        key=lambda v: tuple(int(x) for x in v.split(".") if x.isdigit()),
    )
    return Manifest(
        format_version=versions[-1] if versions else "",
        max_volume_ml=float(max_volume_ml),
        n_classes=n_classes(max_volume_ml),
        image_size=config.image_size,
        tolerance_ms=config.tolerance_ms,
        filters=config.filters(),
        trials=entries,
        tactile_mean=list(stats.mean) if stats.n else [],
        tactile_std=list(stats.std) if stats.n else [],
        n_pairs=sum(e.n_pairs for e in entries),
        image_fit=config.image_fit,
        jpeg_quality=config.jpeg_quality,
        counts=totals,
        image_roi=config.image_roi,
        image_roi_px=image_roi_px,
        grip_window_s=config.grip_window_s,
        tactile_tared_mean=list(tared.mean) if tared.n else [],
        tactile_tared_std=list(tared.std) if tared.n else [],
    )


def _no_rows(totals: dict[str, int], n_trials: int, config: LabelConfig) -> str:
    """The line for a dataset whose trials gave no row at all: where their frames went."""
    why = {
        "outside_stable": "outside the stable windows (from --settle-s after hold or fill "
        "starts to the release)",
        "unpaired": f"unpaired (no camera frame within {config.tolerance_ms:g} ms)",
        "excluded_events": "near a slip or deformation (--events exclude)",
        "bad_image": "with an image that does not decode",
        "bad_tactile": "not 27 finite values",
        "duplicate_tactile": "duplicated",
    }
    went = [f"{totals[k]} {text}" for k, text in why.items() if totals.get(k, 0)]
    trials = f"{n_trials} trial{'s' if n_trials > 1 else ''}"
    return (
        f"no rows: the dataset is empty; of the {totals.get('tactile', 0)} tactile frames of "
        f"{trials}: " + ("; ".join(went) if went else "none")
    )
