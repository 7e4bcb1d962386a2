"""What the commands promise for bad input: exit code 2 and one line on stderr, no traceback;
and the inputs that never end (a FIFO, a symlink to /dev/zero, a folder), which a command must
refuse before it reads them: a reader that read "all of it" would hang or fill the memory."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path


def assert_one_line_error(
    code: int, err: str, *needles: object, keep: Callable[[str], bool] | None = None
) -> str:
    """Assert ``code`` is 2 and ``err`` is one line, without a traceback, that holds every
    ``needle`` (as ``str``); returns that line. ``keep``: which stderr lines count (a command
    that also prints progress, e.g. vt-train's epochs)."""
    assert code == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.strip().splitlines() if keep is None or keep(line)]
    assert len(lines) == 1, lines
    for needle in needles:
        assert str(needle) in lines[0], lines
    return lines[0]


def make_fifo(path: Path) -> None:
    """A FIFO at ``path``: a read blocks until a writer comes, which none does."""
    os.mkfifo(path)


def make_dev_zero_link(path: Path) -> None:
    """A symlink at ``path`` to /dev/zero: a read never reaches the end."""
    path.symlink_to("/dev/zero")


def make_directory(path: Path) -> None:
    """A folder where a file is expected."""
    path.mkdir()


ENDLESS: dict[str, Callable[[Path], None]] = {
    "fifo": make_fifo,
    "symlink_to_dev_zero": make_dev_zero_link,
    "directory": make_directory,
}
"""Each endless input by name (the test id), made at a given path."""
