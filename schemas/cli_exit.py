"""How a command's process ends, so that a Ctrl-C at any moment means exit 130 and one line.

Left to the interpreter, a process ends by tearing its modules down, and CPython puts SIGINT
back to its default action before that teardown; with torch loaded it takes most of a second,
and a Ctrl-C in it kills the process by the signal, silently (exit status -2 to its parent).
:func:`end_process` does what the interpreter does at exit that programs rely on (it waits for
the threads that are not daemons and runs the ``atexit`` functions: multiprocessing's children,
Rerun's sinks, temporary folders) with Ctrl-C handled (:meth:`Ending.on_sigint`), then leaves by
``os._exit`` instead of the teardown. Every output was closed by the command before it returned
(the commands write under temporary names and publish by a rename or a link once closed), so
the teardown had nothing of ours left to do.

:func:`schemas.cli.run` uses it for the process's own command line.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import signal
import sys
import threading
from collections.abc import Iterator
from types import FrameType
from typing import Final, NoReturn

EXIT_OK: Final = 0
EXIT_PROBLEMS: Final = 1
EXIT_BAD_INPUT: Final = 2
EXIT_INTERRUPTED: Final = 130
"""The exit codes of every command (:mod:`schemas.cli`)."""


class Ending:
    """The end of a command's process: its exit code once the command has one, and the one
    line a Ctrl-C prints."""

    def __init__(self, line: str, *, prog: str) -> None:
        self.line = line
        self.prog = prog
        self.code: int | None = None
        self._said = False

    def finished(self, code: int) -> None:
        """The command is over with exit code ``code``: from now on a Ctrl-C says so (the
        command's own line, such as vt-train's "run the same command again to resume", no
        longer holds) and still exits 130."""
        if code != EXIT_INTERRUPTED:
            self.line = f"{self.prog}: interrupted after it had finished (its exit code was {code})"
        self.code = code

    def interrupted(self) -> int:
        """Print the line (once) and return exit code 130."""
        if not self._said:
            self._said = True
            print(self.line, file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED

    def on_sigint(self, signum: int, frame: object) -> None:
        """The SIGINT handler once the command is over: the line, unless the command has said
        already that it was interrupted (its exit code is 130), then exit 130 at once."""
        if self.code != EXIT_INTERRUPTED:
            self.interrupted()
        flush_std()
        os._exit(EXIT_INTERRUPTED)


def exit_status(exc: SystemExit) -> int:
    """The exit status a ``SystemExit`` asks for, as the interpreter reads it (a message:
    printed on stderr, status 1)."""
    if exc.code is None or isinstance(exc.code, int):
        return exc.code or EXIT_OK
    print(exc.code, file=sys.stderr)
    return EXIT_PROBLEMS


@contextlib.contextmanager
def sigint_held() -> Iterator[None]:
    """Hold a Ctrl-C over a few system calls that must not be parted (publishing a closed
    file: a link to its name, then the unlink of its temporary name), then act on it as the
    handler in force would. Off the main thread, where Python delivers no signal, it does
    nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list[tuple[int, FrameType | None]] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: held.append((signum, frame)))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if held and callable(previous):
            previous(*held[-1])
        elif held and previous == signal.SIG_DFL:
            os.kill(os.getpid(), signal.SIGINT)


def flush_std() -> None:
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # a closed pipe, a closed file
            stream.flush()


def end_process(ending: Ending) -> NoReturn:
    """Exit with ``ending.code`` (see the module docstring); SIGINT is the caller's to have
    handed to :meth:`Ending.on_sigint` before."""
    flush_std()
    shutdown_threads = getattr(threading, "_shutdown", None)  # the interpreter's first step
    if shutdown_threads is not None:
        shutdown_threads()
    atexit._run_exitfuncs()
    flush_std()
    os._exit(EXIT_PROBLEMS if ending.code is None else ending.code)
