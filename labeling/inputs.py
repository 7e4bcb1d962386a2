"""The inputs of a labeling run and its output folder: the logs found under the inputs, the
dataset folder checked (or created) before anything is written, and its one-writer lock."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

from labeling.contract import MANIFEST_NAME, TRIALS_DIR, read_manifest
from schemas.errors import ConfigError, OutputExistsError
from schemas.files import FolderBusy, lock_folder
from schemas.validate import logs_in_folder

LOCK_NAME = ".vt-label.lock"


def discover_logs(inputs: Sequence[str | os.PathLike[str]], *, out: Path) -> list[Path]:
    """Log files named or found (``*.mcap``, recursively, not hidden) under the inputs.

    Raises :class:`ConfigError` for a path that does not exist or when nothing is found.
    """
    found: dict[Path, None] = {}
    out_resolved = out.resolve()
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            for p in logs_in_folder(path):
                resolved = p.resolve()
                if not resolved.is_relative_to(out_resolved):
                    found.setdefault(resolved)
        elif path.is_file():
            found.setdefault(path.resolve())
        elif path.exists():
            raise ConfigError(f"{path}: not a log file or a folder of logs")
        else:
            raise ConfigError(f"{path}: no such file or folder")
    if not found:
        shown = ", ".join(str(i) for i in inputs[:3]) + (", ..." if len(inputs) > 3 else "")
        raise ConfigError(f"no trial logs (*.mcap) found in {shown}")
    return sorted(found, key=str)


def prepare_output(out: Path) -> None:
    """Create the dataset folder, or check that an existing one is a dataset (or empty)."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    if out.is_dir():
        entries = {p.name for p in out.iterdir()}
        ours = {MANIFEST_NAME, TRIALS_DIR, LOCK_NAME}
        if entries and not entries & ours:
            raise OutputExistsError(
                out, "the folder holds other files and no dataset; give a new or empty folder"
            )
        if MANIFEST_NAME in entries:
            read_manifest(out)  # refuses a dataset of another version before touching it
    try:
        (out / TRIALS_DIR).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot create it ({exc.strerror or exc})") from None
    if not os.access(out / TRIALS_DIR, os.W_OK | os.X_OK):
        raise ConfigError(f"--out {out}: not writable")


@contextlib.contextmanager
def locked(out: Path) -> Iterator[None]:
    """Hold an exclusive lock on the dataset folder: one writer at a time."""
    try:
        handle = lock_folder(out, LOCK_NAME)
    except FolderBusy:
        raise ConfigError(f"--out {out}: another vt-label is writing this dataset") from None
    try:
        yield
    finally:
        handle.close()
