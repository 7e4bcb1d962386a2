"""The batch folder that ``vt-record`` and ``vt-fill`` share: lock, settings file, trial files.

A batch is a folder of trial logs (``trial_0000.mcap``, ... for ``vt-record``, ``fill_0000.mcap``,
... for ``vt-fill``) and ``batch.json``, which records the batch's settings so that ``--resume``
continues the same batch and refuses options that contradict it. What both commands share:

- one writer per folder: :class:`BatchLock` takes the folder's ``flock`` without waiting (the
  same lock file for both commands, so they never write one folder at once);
- ``batch.json`` written once (:func:`write_settings_file`: exclusively, after an fsync, never
  replaced) and read back on ``--resume`` (:func:`read_settings_file`);
- per-trial seeds (:func:`trial_seed`): trial ``i``'s from the batch seed and ``i`` alone, so a
  trial's content does not depend on which trials came before it, on resuming, or on the size of
  the batch;
- trial ids (:func:`batch_id`, :func:`trial_id`): ``<batch id>-<index>``, the batch id naming
  the command's kind of trial, the rig and the seed (simulated) or the start time (hardware),
  so that trials of different batches labelled into one dataset never share an id;
- never overwriting: a trial file that exists is skipped on ``--resume``; a partial file (a trial
  cut short) stops ``--resume`` until ``vt-recover`` has rebuilt it (:func:`check_partial`);
- Ctrl-C (:func:`sigint_stops`, :func:`run_trials`): the first SIGINT ends the current trial
  cleanly (its log closed as ``interrupted``) and stops the batch; a second raises
  KeyboardInterrupt at once. The handler is installed with :func:`signal.signal`, so it also
  holds in a process that inherited SIGINT ignored (a job started in the background by a shell
  without job control, where Python installs no KeyboardInterrupt handler of its own).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Generic, TypeVar

import numpy as np

from recorder.config import MAX_SETTINGS_FILE_BYTES
from recorder.protocol import StopSignal
from recorder.writer import partial_path
from schemas.errors import ConfigError, DiskFullError, OutputExistsError
from schemas.files import FileReadError, FolderBusy, lock_folder, read_regular

BATCH_FILE = "batch.json"
LOCK_NAME = ".vt-record.lock"
"""The batch folder's lock file: held (``flock``) by the one command writing the batch."""


# -- seeds and ids -----------------------------------------------------------------------------


def trial_seed(batch_seed: int, index: int) -> int:
    """The seed of trial ``index`` of a batch: a 63-bit integer from NumPy's ``SeedSequence``
    over (batch seed, index), independent of every other trial."""
    words = np.random.SeedSequence(batch_seed, spawn_key=(index,)).generate_state(2, np.uint32)
    return int((int(words[0]) << 31) ^ int(words[1]))


def batch_id(*, rig: str, kind: str, seed: int, variant: str = "") -> str:
    """The one naming scheme of batches: ``<rig>-<kind>-s<seed><variant>`` for the simulated rig
    (named by what makes it reproducible), ``<rig>-<kind><variant>-<UTC start>`` for hardware
    (a rig never records the same trial twice). ``kind`` names what the command records
    (``static``, ``fill``: ``vt-record``'s scenarios; ``closedloop``: ``vt-fill``);
    ``variant`` (``-nocam``, ``-<digest>``) tells apart batches that share the rest."""
    if rig == "sim":
        return f"sim-{kind}-s{seed}{variant}"
    return f"{rig}-{kind}{variant}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"


def settings_digest(values: Mapping[str, Any]) -> str:
    """Eight hex digits of SHA-256 over ``values`` as sorted JSON: a batch id's variant for
    settings too many to spell out (a model id, a target, a flow)."""
    text = json.dumps(dict(values), sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:8]


def trial_id(batch: str, index: int, *, prefix: str, suffix: str = "") -> str:
    """``<batch id>-<index:04d><suffix>``; ``<prefix><index:04d><suffix>`` for a batch without an
    id (recorded before batch ids existed)."""
    return f"{batch}-{index:04d}{suffix}" if batch else f"{prefix}{index:04d}{suffix}"


def trial_file(out: Path, index: int, *, prefix: str, suffix: str = "") -> Path:
    """The log of trial ``index``: ``<prefix><index:04d><suffix>.mcap`` in the batch folder."""
    return out / f"{prefix}{index:04d}{suffix}.mcap"


def recorded(out: Path, *, prefix: str, suffixes: Iterable[str] = ("",)) -> dict[int, set[str]]:
    """The trial logs in ``out``: index -> the suffixes recorded for it."""
    found: dict[int, set[str]] = {}
    if not out.is_dir():
        return found
    wanted = tuple(suffixes)
    for p in out.glob(f"{prefix}*.mcap"):
        rest = p.stem.removeprefix(prefix)
        digits = rest[: len(rest) - len(rest.lstrip("0123456789"))]
        if digits and rest[len(digits) :] in wanted:
            found.setdefault(int(digits), set()).add(rest[len(digits) :])
    return found


# -- the folder --------------------------------------------------------------------------------


def require_resume(out: Path, *, logs: int, resume: bool, what: str) -> None:
    """A folder holding trial logs or ``batch.json`` is continued only with ``--resume``
    (:class:`OutputExistsError` otherwise); ``what`` names the logs (``trial logs``)."""
    if (logs or (out / BATCH_FILE).exists()) and not resume:
        held = f"{logs} {what}" if logs else BATCH_FILE
        raise OutputExistsError(
            out, f"it holds {held}; pass --resume to continue it or another --out"
        )


def check_partial(final: Path) -> None:
    """Refuse to resume past a trial cut short (its partial file is there)."""
    partial = partial_path(final)
    if partial.exists():
        raise ConfigError(
            f"{partial}: {final.stem} was cut short; run `vt-recover {partial}` (it becomes "
            f"{final.name}) or move it away, then --resume"
        )


def clean_stale(out: Path, finished: Iterable[Path], *, prefix: str) -> None:
    """What a crash left that is ours by name: a second name of a finished trial, the space
    reserves of trials cut short. Only under the batch lock (a running batch's reserve is live)."""
    for final in finished:
        _drop_stale_link(final)
    if out.is_dir():
        for stale in out.glob(f".{prefix}*.mcap.reserve"):
            stale.unlink(missing_ok=True)


def _drop_stale_link(final: Path) -> None:
    """A crash between linking a finished trial and unlinking its partial name leaves two names
    for one file; the extra name is removed (the data stays under the final one)."""
    partial = partial_path(final)
    with contextlib.suppress(OSError):
        if partial.exists() and os.path.samefile(partial, final):
            partial.unlink()


class BatchLock:
    """The batch folder's lock, held by the one ``command`` writing the batch.

    A folder that exists is locked at once, so that a batch being written there is reported as
    such (not as the trial it is writing, cut short). A new folder is created and locked by
    :meth:`create` once the caller knows it will record (a bad rig config leaves no folder)."""

    def __init__(self, out: Path, *, command: str) -> None:
        self.out = out
        self.command = command
        self._handle: IO[str] | None = self._take() if out.is_dir() else None

    @property
    def held(self) -> bool:
        return self._handle is not None

    def create(self) -> bool:
        """Create the folder and lock it if not held yet; True when it was taken now (plan the
        batch again then: another command may have started in the folder meanwhile)."""
        if self._handle is not None:
            return False
        try:
            self.out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DiskFullError(
                f"--out {self.out}: cannot create it ({exc.strerror or exc})"
            ) from None
        self._handle = self._take()
        return True

    def close(self) -> None:
        if self._handle is not None:
            self._handle.close()
            self._handle = None

    def __enter__(self) -> BatchLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _take(self) -> IO[str]:
        try:
            return lock_folder(self.out, LOCK_NAME)
        except FolderBusy:
            raise ConfigError(
                f"--out {self.out}: another {self.command} is writing this batch; wait for it "
                "to finish, then --resume, or use another --out"
            ) from None


def read_settings_file(path: Path) -> dict[str, Any]:
    """The JSON object in ``batch.json``; :class:`ConfigError` (one line) if it is not one."""
    try:
        raw = read_regular(path, limit=MAX_SETTINGS_FILE_BYTES, what="batch settings file")
        stored = json.loads(raw.decode("utf-8"))
        if not isinstance(stored, dict):
            raise TypeError(f"a JSON {type(stored).__name__}, not an object")
    except FileReadError as exc:
        raise ConfigError(f"{path}: unreadable batch settings ({exc.detail})") from None
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{path}: unreadable batch settings ({exc})") from None
    return stored


S = TypeVar("S")


def load_settings(path: Path, cls: Callable[..., S]) -> S:
    """``cls(**batch.json)``; :class:`ConfigError` for a file that does not hold ``cls``."""
    stored = read_settings_file(path)
    try:
        return cls(**stored)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{path}: unreadable batch settings ({exc})") from None


def contradiction(settings: object, given: Mapping[str, Any]) -> tuple[str, Any, Any] | None:
    """The first given (not None) value that differs from the batch's: (key, given, stored)."""
    for key, value in given.items():
        if value is not None and value != getattr(settings, key):
            return key, value, getattr(settings, key)
    return None


def write_settings_file(path: Path, text: str) -> None:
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
            f.write(text)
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


# -- running -----------------------------------------------------------------------------------


@contextlib.contextmanager
def sigint_stops(stop: StopSignal) -> Iterator[None]:
    """First Ctrl-C: end the current trial cleanly; second: KeyboardInterrupt at once.

    Only the main thread receives signals; elsewhere (a batch run from a worker thread) this does
    nothing, and Ctrl-C is the main thread's to handle."""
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


T = TypeVar("T")
R = TypeVar("R")


@dataclass(slots=True)
class TrialsRun(Generic[R]):
    """What :func:`run_trials` recorded, and why it stopped early if it did."""

    done: list[R] = field(default_factory=list)
    interrupted: bool = False
    """Ctrl-C: before a trial, or the last trial closed as ``interrupted``."""
    failed: R | None = None
    """The trial that ended neither complete nor interrupted (a device or write error)."""


def run_trials(
    pending: Iterable[T],
    record: Callable[[T], R],
    *,
    status: Callable[[R], str],
    stop: StopSignal,
) -> TrialsRun[R]:
    """Record the pending trials one after another (``record(item)``), stopping at Ctrl-C (a
    stop requested before a trial, or a trial that ended ``interrupted``) and at the first trial
    that did not complete (its log is kept; the batch's later trials would meet the same fault).
    """
    run: TrialsRun[R] = TrialsRun()
    for item in pending:
        if stop.is_set():
            run.interrupted = True
            break
        trial = record(item)
        run.done.append(trial)
        ended = status(trial)
        if ended == "interrupted":
            run.interrupted = True
            break
        if ended != "complete":
            run.failed = trial
            break
    return run
