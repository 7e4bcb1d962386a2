"""The console scripts of ``[project.scripts]``: Ctrl-C handled first, the command loaded next.

A command's module imports numpy, torch, polars or rerun, which takes up to half a second;
left to the interpreter, a Ctrl-C in that time is a ``KeyboardInterrupt`` traceback from
inside an import. Each function here installs a SIGINT handler (one line, exit 130 at once:
the command has opened nothing yet) before it imports the command's module, and then calls
the command's entry point, whose :func:`schemas.cli.run` takes Ctrl-C over from there. This
module imports nothing heavy, and names the commands' modules only as strings (they sit above
``schemas``). ``python -m MODULE`` runs a module without it: the same command, with the
traceback window at start-up.

What remains is the interpreter's own start, before it runs the console script: for its first
hundredths of a second it has no handler and a Ctrl-C kills it (no line; a shell reports exit
status 130), then, while it imports ``site`` (with an editable install's path hooks), a Ctrl-C
is Python's traceback and exit status 1.
"""

from __future__ import annotations

import os
import signal
import sys

TYPE_CHECKING = False  # typing's flag without typing, which takes longer to load than the rest
if TYPE_CHECKING:
    from collections.abc import Callable
    from typing import Final, NoReturn

EXIT_INTERRUPTED: Final = 130
""":data:`schemas.cli_exit.EXIT_INTERRUPTED`, not imported from there: it loads typing."""

COMMANDS: Final[dict[str, str]] = {
    "vt-record": "recorder.cli:record_main",
    "vt-check": "recorder.cli:check_main",
    "vt-recover": "recorder.cli:recover_main",
    "vt-label": "labeling.cli:main",
    "vt-train": "training.cli:main",
    "vt-replay": "replay.cli:replay_main",
    "vt-fill": "replay.fill_cli:fill_main",
    "vt-view": "replay.view_cli:main",
    "vt-eval": "replay.eval_cli:main",
    "vt-export": "labeling.export_cli:main",
}
"""Each command and its entry point (``module:function``, called with no arguments: the
process's own command line)."""


def launch(prog: str) -> NoReturn:
    """Run the command ``prog`` of :data:`COMMANDS` as this process, which it ends."""
    signal.signal(signal.SIGINT, _on_sigint(f"{prog}: interrupted"))
    module, _, name = COMMANDS[prog].partition(":")
    __import__(module)  # an import statement's path (audited as "import", as tests rely on)
    raise SystemExit(getattr(sys.modules[module], name)())


def _on_sigint(line: str) -> Callable[[int, object], None]:
    """The handler while the command loads: ``line`` on stderr, exit 130 at once."""

    def handler(signum: int, frame: object) -> None:
        print(line, file=sys.stderr, flush=True)
        os._exit(EXIT_INTERRUPTED)

    return handler


def vt_record() -> NoReturn:
    launch("vt-record")


def vt_check() -> NoReturn:
    launch("vt-check")


def vt_recover() -> NoReturn:
    launch("vt-recover")


def vt_label() -> NoReturn:
    launch("vt-label")


def vt_train() -> NoReturn:
    launch("vt-train")


def vt_replay() -> NoReturn:
    launch("vt-replay")


def vt_fill() -> NoReturn:
    launch("vt-fill")


def vt_view() -> NoReturn:
    launch("vt-view")


def vt_eval() -> NoReturn:
    launch("vt-eval")


def vt_export() -> NoReturn:
    launch("vt-export")
