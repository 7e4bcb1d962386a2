"""A recording process for the crash tests, started once and forked per run.

Importing the simulated rig, OpenCV and the MCAP stack takes about a second; the crash tests
kill many recordings, so this process imports once, then forks one child per request line read
from stdin::

    DIR SIDE TRIALS SEED HOLD_S FLUSH_S

followed, when the test is done signalling it, by a line ``reap``.

The child records a batch (``vt-record --rig sim --out DIR --trials TRIALS --seed SEED --hold-s
HOLD_S --flush-interval-s FLUSH_S --resume``, through the same ``run_batch`` the command calls) and,
after every message the writer thread has handed to the TrialWriter, appends 9 bytes to SIDE:
the message's log time (int64, little endian) and its topic's index in ``schemas.topics.TOPICS``.
Those appends are plain ``write`` calls, so they survive a SIGKILL of the child: SIDE is what
the recorder had written when it died. This process prints ``pid PID`` when a child starts and
``exit PID STATUS`` when it ends.
"""

from __future__ import annotations

import os
import struct
import sys
from pathlib import Path

import rigs.sim  # noqa: F401  - imported before forking, so each child starts warm
from recorder.batch import run_batch
from recorder.config import RecordConfig
from schemas.topics import TOPICS

TOPIC_INDEX = {name: i for i, name in enumerate(TOPICS)}
SIDE_RECORD = struct.Struct("<qB")


def _child(out: Path, side: Path, trials: int, seed: int, hold_s: float, flush_s: float) -> int:
    fd = os.open(side, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)

    def on_written(topic: str, log_time_ns: int) -> None:
        os.write(fd, SIDE_RECORD.pack(log_time_ns, TOPIC_INDEX[topic]))

    cfg = RecordConfig(
        out=out,
        trials=trials,
        seed=seed,
        hold_s=hold_s,
        flush_interval_s=flush_s,
        resume=True,
        quiet=True,
    )
    result = run_batch(cfg, on_written=on_written)
    return 0 if result.error is None and not result.interrupted else 2


def main() -> None:
    for line in sys.stdin:
        out, side, trials, seed, hold_s, flush_s = line.split()
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                code = _child(
                    Path(out), Path(side), int(trials), int(seed), float(hold_s), float(flush_s)
                )
            finally:
                os._exit(code)
        print(f"pid {pid}", flush=True)
        # Reaped only when asked, so the pid cannot be reused by another process before the
        # test has sent its signal (a finished child stays a zombie until then).
        sys.stdin.readline()
        _, status = os.waitpid(pid, 0)
        print(f"exit {pid} {status}", flush=True)


if __name__ == "__main__":
    main()
