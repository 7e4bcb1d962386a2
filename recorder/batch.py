"""Batch collection, as in the paper's automated data collection: ``vt-record``.

A batch is a folder of trials ``trial_0000.mcap``, ``trial_0001.mcap``, ... and ``batch.json``,
which records the batch's settings (seed, scenario, volumes) so that ``--resume`` continues the
same batch. Trial ``i`` is recorded with a seed derived from the batch seed and ``i`` alone
(:func:`trial_seed`), so a trial's content does not depend on which trials came before it, on
resuming, or on how many trials the batch has.

Never overwritten: a trial file that exists is skipped on ``--resume`` and refused otherwise; a
partial file (a trial cut short) stops ``--resume`` until ``vt-recover`` has rebuilt it.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import IO, Any, TextIO

import numpy as np

import rigs.factory
from recorder.config import MAX_SETTINGS_FILE_BYTES, RecordConfig
from recorder.live import LiveView
from recorder.progress import Progress
from recorder.protocol import FillController, ProtocolConfig, StopSignal
from recorder.session import RecordingConfig, StreamStats, TrialResult, WrittenHook, record_trial
from recorder.writer import partial_path
from rigs.rig import Rig, TrialSpec
from schemas.errors import ConfigError, DiskFullError, OutputExistsError, VtError
from schemas.files import FileReadError, FolderBusy, lock_folder, read_regular
from schemas.metadata import MAX_VOLUME_ML

BATCH_FILE = "batch.json"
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


def trial_seed(batch_seed: int, index: int) -> int:
    """The seed of trial ``index`` of a batch: a 63-bit integer from NumPy's ``SeedSequence``
    over (batch seed, index), independent of every other trial."""
    words = np.random.SeedSequence(batch_seed, spawn_key=(index,)).generate_state(2, np.uint32)
    return int((int(words[0]) << 31) ^ int(words[1]))


def trial_id(index: int) -> str:
    return f"{TRIAL_PREFIX}{index:04d}"


def default_batch_id(settings: BatchSettings) -> str:
    """Simulated batches are named by what makes them reproducible (scenario and seed);
    hardware batches by the UTC time they started, since a rig never records the same trial twice.
    A camera-free simulated batch ends in ``-nocam``: its trials have the tactile streams of the
    batch with a camera and the same seed, but no frames."""
    if settings.rig == "sim":
        return f"sim-{settings.scenario}-s{settings.seed}" + ("" if settings.camera else "-nocam")
    return f"{settings.rig}-{settings.scenario}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"


def trial_path(out: Path, index: int) -> Path:
    return out / f"{trial_id(index)}.mcap"


def trial_spec(settings: BatchSettings, index: int) -> TrialSpec:
    """The spec of trial ``index``; the rig draws volume and perturbations from its seed."""
    fill = settings.scenario == "fill"
    return TrialSpec(
        trial_id=f"{settings.batch_id}-{index:04d}" if settings.batch_id else trial_id(index),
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
    recorded = _recorded(out)
    batch_file = out / BATCH_FILE
    if (recorded or batch_file.exists()) and not cfg.resume:
        what = f"{len(recorded)} trial logs" if recorded else BATCH_FILE
        raise OutputExistsError(
            out, f"it holds {what}; pass --resume to continue it or another --out"
        )
    given = _given_settings(cfg)
    if cfg.resume and batch_file.exists():
        settings = _resume_settings(batch_file, given)
    elif cfg.resume and recorded:
        raise ConfigError(f"{out} holds trial logs but no {BATCH_FILE}; cannot resume it")
    else:
        settings = BatchSettings(**{k: v for k, v in given.items() if v is not None})
        settings = replace(settings, batch_id=default_batch_id(settings))
    trials = cfg.trials if cfg.trials is not None else max(1, len(recorded))
    existing = sorted(i for i in recorded if i < trials)
    pending = [i for i in range(trials) if i not in set(recorded)]
    for i in pending:
        _check_partial(trial_path(out, i))
    return BatchPlan(settings=settings, trials=trials, pending=pending, existing=existing)


def _clean_stale(out: Path, plan: BatchPlan) -> None:
    """What a crash left that is ours by name: a second name of a finished trial, the space
    reserves of trials cut short. Only under the batch lock (a running batch's reserve is live)."""
    for i in plan.existing:
        _drop_stale_link(trial_path(out, i))
    if out.is_dir():
        # Space reserves of trials cut short by a crash (zero-filled, ours by name).
        for stale in out.glob(f".{TRIAL_PREFIX}*.mcap.reserve"):
            stale.unlink(missing_ok=True)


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
    try:
        raw = read_regular(batch_file, limit=MAX_SETTINGS_FILE_BYTES, what="batch settings file")
        stored = json.loads(raw.decode("utf-8"))
        if not isinstance(stored, dict):
            raise TypeError(f"a JSON {type(stored).__name__}, not an object")
        settings = BatchSettings(**stored)
    except FileReadError as exc:
        raise ConfigError(f"{batch_file}: unreadable batch settings ({exc.detail})") from None
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{batch_file}: unreadable batch settings ({exc})") from None
    for key, value in given.items():
        if value is not None and value != getattr(settings, key):
            if key == "camera":
                raise ConfigError(
                    f"--no-camera contradicts the batch being resumed (recorded with a camera, "
                    f"{batch_file}); drop it or use another --out"
                )
            flag = {
                "fill_to_ml": "--fill-to",
                "volume_ml": "--volume",
                "flow_ml_s": "--flow",
                "grip_force_n": "--grip-force",
            }.get(key, f"--{key.removesuffix('_s')}")
            raise ConfigError(
                f"{flag} {value} contradicts the batch being resumed ({key} = "
                f"{getattr(settings, key)} in {batch_file}); drop it or use another --out"
            )
    return settings


def _recorded(out: Path) -> list[int]:
    if not out.is_dir():
        return []
    found = []
    for p in out.glob(f"{TRIAL_PREFIX}*.mcap"):
        digits = p.stem.removeprefix(TRIAL_PREFIX)
        if digits.isdigit():
            found.append(int(digits))
    return sorted(found)


def _check_partial(final: Path) -> None:
    partial = partial_path(final)
    if partial.exists():
        raise ConfigError(
            f"{partial}: {final.stem} was cut short; run `vt-recover {partial}` (it becomes "
            f"{final.name}) or move it away, then --resume"
        )


def _drop_stale_link(final: Path) -> None:
    """A crash between linking a finished trial and unlinking its partial name leaves two names
    for one file; the extra name is removed (the data stays under the final one)."""
    partial = partial_path(final)
    with contextlib.suppress(OSError):
        if partial.exists() and os.path.samefile(partial, final):
            partial.unlink()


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
    Ctrl-C raises KeyboardInterrupt at once.
    """
    cfg.validate()
    # A folder that exists: its writer first, so that a batch being recorded there is reported
    # as such (not as the trial it is writing, cut short). A new folder is locked once created.
    lock = _batch_lock(cfg.out) if cfg.out.is_dir() else None
    try:
        return _run_locked(
            cfg,
            lock,
            rig_factory=rig_factory,
            fill_controller=fill_controller,
            protocol_config=protocol_config,
            on_written=on_written,
            stderr=stderr,
        )
    finally:
        if lock is not None:
            lock.close()


def _run_locked(
    cfg: RecordConfig,
    lock: IO[str] | None,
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
    with _sigint_stops(stop), contextlib.ExitStack() as held:
        # The rig first: a bad config or a missing device leaves no folder behind.
        rig = rig_factory(cfg)
        try:
            rig.connect()
            if lock is None:
                _make_folder(out)
                held.enter_context(contextlib.closing(_batch_lock(out)))
                # planned again under the lock: another batch may have started meanwhile
                plan = plan_batch(cfg)
                result.skipped = len(plan.existing)
                if not plan.pending:
                    return result
            _clean_stale(out, plan)
            _write_batch_file(out / BATCH_FILE, plan.settings)
            progress = Progress(
                total=plan.trials,
                pending=len(plan.pending),
                stream=err,
                enabled=not cfg.quiet,
                hold_s=plan.settings.hold_s,
            )
            live = LiveView.start(cfg.rerun, stderr=err) if cfg.rerun else None
            try:
                progress.begin(seed=plan.settings.seed, skipped=len(plan.existing))
                for index in plan.pending:
                    if stop.is_set():
                        result.interrupted = True
                        break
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
                        observers=[live.sink] if live is not None else [],
                        on_written=on_written,
                        stats=stats,
                    )
                    result.results.append(trial)
                    progress.trial_done(trial)
                    if trial.status == "interrupted":
                        result.interrupted = True
                        break
                    if trial.status != "complete":
                        result.error = VtError(trial.message())
                        break
            finally:
                if live is not None:
                    live.close()
        finally:
            rig.disconnect()
            if progress is not None:
                progress.end()
    return result


LOCK_NAME = ".vt-record.lock"
"""The batch folder's lock file: held (``flock``) by the one ``vt-record`` writing the batch."""


def _make_folder(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DiskFullError(f"--out {out}: cannot create it ({exc.strerror or exc})") from None


def _batch_lock(out: Path) -> IO[str]:
    """Take the batch folder's lock without waiting; returns the open lock file (closing it
    releases the lock). Raises :class:`ConfigError` at once when another ``vt-record`` holds it."""
    try:
        return lock_folder(out, LOCK_NAME)
    except FolderBusy:
        raise ConfigError(
            f"--out {out}: another vt-record is writing this batch; wait for it to finish, "
            "then --resume, or use another --out"
        ) from None


def _write_batch_file(path: Path, settings: BatchSettings) -> None:
    """Create ``batch.json`` once (exclusively; a resumed batch keeps its file).

    Written under a temporary name, fsynced, then linked to its name, which fails rather than
    replace a file: a write that fails (a full disk) raises :class:`DiskFullError` and leaves
    the folder as it was, without a partial ``batch.json``."""
    if path.exists() or path.is_symlink():
        return
    tmp = path.with_name(f".{path.name}.partial")
    try:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        with open(tmp, "x", encoding="utf-8") as f:
            f.write(settings.to_json())
            f.flush()
            os.fsync(f.fileno())
        with contextlib.suppress(FileExistsError):
            os.link(tmp, path)
    except OSError as exc:
        raise DiskFullError(
            f"{path}: cannot write the batch settings ({exc.strerror or exc}); nothing was recorded"
        ) from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


@contextlib.contextmanager
def _sigint_stops(stop: StopSignal) -> Iterator[None]:
    """First Ctrl-C: end the current trial cleanly; second: KeyboardInterrupt at once."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: object) -> None:
        if not stop.request("interrupted", "interrupted by Ctrl-C"):
            raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
