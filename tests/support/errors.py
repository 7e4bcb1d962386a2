"""What the commands promise for bad input: exit code 2 and one line on stderr, no traceback."""

from __future__ import annotations

from collections.abc import Callable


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
