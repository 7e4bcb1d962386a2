"""Reading input files without trusting them to end: regular files only, bounded reads.

Every reader of a log, a checkpoint, a dataset manifest or a settings file goes through
:func:`open_regular` or :func:`read_regular`. A path that is not a regular file (a directory, a
FIFO, a device such as ``/dev/zero``, or a symlink to one of them) is refused before anything
is read from it, and a read never asks for more than the file's size (or a smaller limit the
format sets): a file that grows while it is read is read up to the size it had when opened.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import IO, BinaryIO

from schemas.errors import DiskFullError, VtError

CONFIG_FILE_LIMIT = 1 << 20
"""Bytes a TOML settings file (rig config, sim config, preset) may have: 1 MiB."""


class FileReadError(VtError):
    """A path cannot be read as a regular file; ``detail`` says why (without the path)."""

    def __init__(self, path: object, detail: str) -> None:
        self.path = path
        self.detail = detail
        super().__init__(f"{path}: {detail}")


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _refuse(path: object, mode: int, what: str) -> FileReadError:
    kind = _kind(mode)
    return FileReadError(path, f"is {kind}, not a regular file; refusing to read it as a {what}")


@contextlib.contextmanager
def open_regular(
    path: str | os.PathLike[str], *, what: str = "file"
) -> Iterator[tuple[BinaryIO, int]]:
    """Open ``path`` for reading if it is a regular file; yields ``(file, size at open)``.

    Raises :class:`FileReadError` for a missing or unreadable path or anything but a regular
    file (checked before opening, so a device is never opened, and again on the open file).
    """
    try:
        before = os.stat(path)
    except FileNotFoundError:
        raise FileReadError(path, "no such file") from None
    except OSError as exc:
        raise FileReadError(path, f"cannot read ({exc.strerror or exc})") from None
    if not stat.S_ISREG(before.st_mode):
        raise _refuse(path, before.st_mode, what)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except OSError as exc:
        raise FileReadError(path, f"cannot read ({exc.strerror or exc})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):  # replaced between the check and the open
            raise _refuse(path, st.st_mode, what)
        os.set_blocking(fd, True)
        f = os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
    with f:
        yield f, st.st_size


def read_regular(
    path: str | os.PathLike[str], *, limit: int | None = None, what: str = "file"
) -> bytes:
    """The bytes of the regular file ``path``: at most its size when opened, and a file over
    ``limit`` bytes is refused unread. Raises :class:`FileReadError`."""
    with open_regular(path, what=what) as (f, size):
        if limit is not None and size > limit:
            raise FileReadError(
                path, f"{size} bytes, more than the {limit} bytes a {what} may have"
            )
        try:
            return f.read(size)
        except OSError as exc:
            raise FileReadError(path, f"cannot read ({exc.strerror or exc})") from None


class FolderBusy(VtError):
    """Another process holds a folder's lock (:func:`lock_folder`)."""


def lock_folder(folder: Path, name: str) -> IO[str]:
    """Take the exclusive ``flock`` on ``folder / name`` without waiting; the returned handle
    holds it until closed (or the process ends, however it ends).

    Raises :class:`FolderBusy` at once when another process holds it, and
    :class:`~schemas.errors.DiskFullError` when the lock file cannot be created; each caller
    words the busy case for its own command."""
    try:
        handle: IO[str] = open(folder / name, "a", encoding="utf-8")  # noqa: SIM115
    except OSError as exc:
        raise DiskFullError(
            f"{folder}: cannot create the lock file {name} ({exc.strerror or exc})"
        ) from None
    try:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        raise FolderBusy(f"{folder}: locked by another process") from None
    except BaseException:
        handle.close()
        raise
    return handle
