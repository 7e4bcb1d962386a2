"""Batch collection, as in the paper's automated data collection: ``vt-record``.

A batch is a folder of trials ``trial_0000.mcap``, ``trial_0001.mcap``, ... and ``batch.json``,
which records the batch's settings (seed, scenario, volumes) so that ``--resume`` continues the
same batch. The folder's machinery (its lock, ``batch.json``, per-trial seeds, trial ids, partial
files, Ctrl-C) is :mod:`recorder.batch_folder`, which ``vt-fill`` runs its fills through too.

Never overwritten: a trial file that exists is skipped on ``--resume`` and refused otherwise; a
partial file (a trial cut short) stops ``--resume`` until ``vt-recover`` has rebuilt it.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, TextIO

import rigs.factory
from recorder.batch_folder import (
    BATCH_FILE,
    BatchLock,
    batch_id,
    check_partial,
    clean_stale,
    contradiction,
    load_settings,
    recorded,
    require_resume,
    run_trials,
    sigint_stops,
    trial_file,
    write_settings_file,
)
from recorder.batch_folder import LOCK_NAME as LOCK_NAME  # where tests and tools look for it
from recorder.batch_folder import trial_id as _trial_id
from recorder.batch_folder import trial_seed as trial_seed
from recorder.config import RecordConfig
from recorder.live import LiveView
from recorder.progress import Progress
from recorder.protocol import FillController, ProtocolConfig, StopSignal
from recorder.session import RecordingConfig, TrialResult, record_trial
from recorder.writer_thread import StreamStats, WrittenHook
from rigs.rig import Rig, TrialSpec
from schemas.cli import shown_option_of
from schemas.errors import ConfigError, VtError
from schemas.metadata import MAX_VOLUME_ML

TRIAL_PREFIX = "trial_"


@dataclass(frozen=True, slots=True)
class BatchSettings:
    """What makes a batch a batch: stored in ``batch.json``, checked on ``--resume``."""

    seed: int = 0
    scenario: str = "static"
    volume_ml: float | None = None
    fill_to_ml: float | None = None
    flow_ml_s: float | None = None
    hold_s: float = 5.0
    grip_force_n: float | None = None
    rig: str = "sim"
    camera: bool = True
    """False: recorded with ``--no-camera`` (a camera-free simulated rig). Batches recorded
    before the option existed had a camera."""
    batch_id: str = ""
    """Prefix of the batch's trial ids, so that trials of different batches never share an id
    (the dataset and the grouped folds key on it). Empty in batches recorded before it existed:
    their trials keep the ids ``trial_NNNN``."""

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2) + "\n"


@dataclass(slots=True)
class BatchPlan:
    settings: BatchSettings
    trials: int
    pending: list[int]
    existing: list[int]


@dataclass(slots=True)
class BatchResult:
    results: list[TrialResult] = field(default_factory=list)
    skipped: int = 0
    interrupted: bool = False
    error: VtError | None = None


def trial_id(index: int) -> str:
    """The id of trial ``index`` of a batch recorded before batch ids existed."""
    return _trial_id("", index, prefix=TRIAL_PREFIX)


def default_batch_id(settings: BatchSettings) -> str:
    """Simulated batches are named by what makes them reproducible (scenario and seed);
    hardware batches by the UTC time they started, since a rig never records the same trial twice.
    A camera-free simulated batch ends in ``-nocam``: its trials have the tactile streams of the
    batch with a camera and the same seed, but no frames. The scheme is
    :func:`recorder.batch_folder.batch_id`, which vt-fill's batches follow too."""
    variant = "" if settings.camera or settings.rig != "sim" else "-nocam"
    return batch_id(rig=settings.rig, kind=settings.scenario, seed=settings.seed, variant=variant)


def trial_path(out: Path, index: int) -> Path:
    return trial_file(out, index, prefix=TRIAL_PREFIX)


def trial_spec(settings: BatchSettings, index: int) -> TrialSpec:
    """The spec of trial ``index``; the rig draws volume and perturbations from its seed."""
    fill = settings.scenario == "fill"
    return TrialSpec(
        trial_id=_trial_id(settings.batch_id, index, prefix=TRIAL_PREFIX),
        scenario=settings.scenario,
        volume_ml=(settings.volume_ml or 0.0) if fill else settings.volume_ml,
        target_ml=settings.fill_to_ml if fill else None,
        flow_ml_s=settings.flow_ml_s,
        hold_s=settings.hold_s,
        grip_force_n=settings.grip_force_n,
        seed=trial_seed(settings.seed, index),
        batch_index=index,
    )


# -- planning ----------------------------------------------------------------------------------


def plan_batch(cfg: RecordConfig) -> BatchPlan:
    """Resolve the settings (``batch.json`` on resume) and list the trials still to record.

    Raises :class:`OutputExistsError` for a folder holding a batch without ``--resume``,
    :class:`ConfigError` for options that contradict the batch being resumed or for a trial
    cut short that needs ``vt-recover`` first.
    """
    cfg.validate()
    out = cfg.out
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file, not a folder")
    held = _recorded(out)
    batch_file = out / BATCH_FILE
    require_resume(out, logs=len(held), resume=cfg.resume, what="trial logs")
    given = _given_settings(cfg)
    if cfg.resume and batch_file.exists():
        settings = _resume_settings(batch_file, given)
    elif cfg.resume and held:
        raise ConfigError(f"{out} holds trial logs but no {BATCH_FILE}; cannot resume it")
    else:
        settings = BatchSettings(**{k: v for k, v in given.items() if v is not None})
        settings = replace(settings, batch_id=default_batch_id(settings))
    trials = cfg.trials if cfg.trials is not None else max(1, len(held))
    existing = sorted(i for i in held if i < trials)
    pending = [i for i in range(trials) if i not in set(held)]
    for i in pending:
        check_partial(trial_path(out, i))
    return BatchPlan(settings=settings, trials=trials, pending=pending, existing=existing)


def _given_settings(cfg: RecordConfig) -> dict[str, Any]:
    return {
        "seed": cfg.seed,
        "scenario": None if cfg.fill_to_ml is None else "fill",
        "volume_ml": cfg.volume_ml,
        "fill_to_ml": cfg.fill_to_ml,
        "flow_ml_s": cfg.flow_ml_s,
        "hold_s": cfg.hold_s,
        "grip_force_n": cfg.grip_force_n,
        "rig": cfg.rig,
        "camera": None if cfg.camera is None else bool(cfg.camera),
    }


def _resume_settings(batch_file: Path, given: dict[str, Any]) -> BatchSettings:
    settings = load_settings(batch_file, BatchSettings)
    found = contradiction(settings, given)
    if found is None:
        return settings
    key, value, stored = found
    if key == "camera":
        raise ConfigError(
            f"--no-camera contradicts the batch being resumed (recorded with a camera, "
            f"{batch_file}); drop it or use another --out"
        )
    flag = shown_option_of(RecordConfig, key)  # the batch's keys are vt-record's fields
    raise ConfigError(
        f"{flag} {value} contradicts the batch being resumed ({key} = {stored} in "
        f"{batch_file}); drop it or use another --out"
    )


def _recorded(out: Path) -> list[int]:
    return sorted(recorded(out, prefix=TRIAL_PREFIX))


# -- running -----------------------------------------------------------------------------------


RigFactory = Callable[[RecordConfig], Rig]


def make_rig(cfg: RecordConfig) -> Rig:
    """The rig ``cfg`` names (:func:`rigs.factory.make_rig`)."""
    return rigs.factory.make_rig(cfg.rig, cfg.config_path, realtime=cfg.realtime, camera=cfg.camera)


def run_batch(
    cfg: RecordConfig,
    *,
    rig_factory: RigFactory = make_rig,
    fill_controller: FillController | None = None,
    protocol_config: ProtocolConfig | None = None,
    on_written: WrittenHook | None = None,
    stderr: TextIO | None = None,
) -> BatchResult:
    """Plan the batch, then record its pending trials one after another.

    Stops at the first trial that does not complete (interrupt, device failure, full disk)
    and reports it in the result; Ctrl-C (SIGINT) ends the current trial cleanly, a second
    Ctrl-C raises KeyboardInterrupt at once (:func:`recorder.batch_folder.sigint_stops`).
    """
    cfg.validate()
    with BatchLock(cfg.out, command="vt-record") as lock:
        return _run_locked(
            cfg,
            lock,
            rig_factory=rig_factory,
            fill_controller=fill_controller,
            protocol_config=protocol_config,
            on_written=on_written,
            stderr=stderr,
        )


def _run_locked(
    cfg: RecordConfig,
    lock: BatchLock,
    *,
    rig_factory: RigFactory,
    fill_controller: FillController | None,
    protocol_config: ProtocolConfig | None,
    on_written: WrittenHook | None,
    stderr: TextIO | None,
) -> BatchResult:
    plan = plan_batch(cfg)
    if cfg.camera is None and not plan.settings.camera:
        cfg = replace(cfg, camera=False)  # resuming a camera-free batch
    out = cfg.out
    err = stderr if stderr is not None else sys.stderr
    result = BatchResult(skipped=len(plan.existing))
    if not plan.pending:
        return result
    stop = StopSignal()
    recording = RecordingConfig(flush_interval_s=cfg.flush_interval_s, max_volume_ml=MAX_VOLUME_ML)
    progress: Progress | None = None
    with sigint_stops(stop):
        # The rig first: a bad config or a missing device leaves no folder behind.
        rig = rig_factory(cfg)
        try:
            rig.connect()
            if lock.create():
                # planned again under the lock: another batch may have started meanwhile
                plan = plan_batch(cfg)
                result.skipped = len(plan.existing)
                if not plan.pending:
                    return result
            clean_stale(out, [trial_path(out, i) for i in plan.existing], prefix=TRIAL_PREFIX)
            write_settings_file(out / BATCH_FILE, plan.settings.to_json())
            progress = Progress(
                total=plan.trials,
                pending=len(plan.pending),
                stream=err,
                enabled=not cfg.quiet,
                hold_s=plan.settings.hold_s,
            )
            live = LiveView.start(cfg.rerun, stderr=err, bind=cfg.bind) if cfg.rerun else None
            observers = [live.sink] if live is not None else []

            def record(index: int) -> TrialResult:
                assert progress is not None
                stats = StreamStats()
                progress.trial_started(index, stats)
                trial = record_trial(
                    rig,
                    trial_spec(plan.settings, index),
                    trial_path(out, index),
                    config=recording,
                    fill_controller=fill_controller,
                    protocol_config=protocol_config,
                    stop=stop,
                    observers=observers,
                    on_written=on_written,
                    stats=stats,
                )
                progress.trial_done(trial)
                return trial

            try:
                progress.begin(seed=plan.settings.seed, skipped=len(plan.existing))
                run = run_trials(plan.pending, record, status=lambda t: t.status, stop=stop)
            finally:
                if live is not None:
                    live.close()
            result.results = run.done
            result.interrupted = run.interrupted
            if run.failed is not None:
                result.error = VtError(run.failed.message())
        finally:
            rig.disconnect()
            if progress is not None:
                progress.end()
    return result
