"""The harness of tests/cli/test_ctrl_c.py: a command run as its console script, SIGINT at a
chosen moment, and what must hold after it.

The moments that need a still point are made one by a ``sitecustomize`` on the child's path
(:data:`SITECUSTOMIZE`): it pauses the command at an audit event (``import`` of a module,
``open`` of a path, ``os.link`` or ``os.rename`` of one) or in an ``atexit`` function
registered before any of the command's own (so it runs last of them), says so on stderr, and
the test interrupts the pause. A pause of no length marks the moment and lets the command go
on (start-up: the signal lands in whatever it imports then). The others wait for a line or a
file.
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from schemas.log import open_log
from tests.support.logs import write_trial_log
from tests.support.replay import tiny_checkpoint
from tests.support.train_cli import write_tiny_preset
from tests.support.training import write_dataset

BIN = Path(sys.executable).parent
MARK = "vt-test:"

SITECUSTOMIZE = f'''
import atexit, os, sys, threading, time

_PARENT = int(os.environ.get("VT_TEST_PARENT", "-1"))
_AT = os.environ.get("VT_TEST_PAUSE_AT", "")
_PAUSE_S = float(os.environ.get("VT_TEST_PAUSE_S", "30"))


def _pause(what):
    print("{MARK} paused at " + what, file=sys.stderr, flush=True)
    time.sleep(_PAUSE_S)


def _install():
    kind, _, arg = _AT.partition(":")
    if kind == "exit":
        atexit.register(_pause, "exit")
        return
    done = []

    def hook(event, args):
        if done or event != kind or os.getppid() != _PARENT:
            return
        if threading.current_thread() is not threading.main_thread():
            return
        if kind == "import":
            hit = args[0] == arg
        elif not args:
            hit = False
        else:
            path = args[0]
            hit = isinstance(path, (str, bytes, os.PathLike)) and arg in os.fsdecode(path)
        if hit:
            done.append(True)
            _pause(kind + " " + arg)

    sys.addaudithook(hook)


if _AT and os.getppid() == _PARENT:
    _install()
'''


@dataclass(frozen=True)
class Inputs:
    root: Path
    model: Path
    log: Path
    raw: Path
    cut: Path
    dataset: Path
    preset: Path


def make_inputs(root: Path) -> Inputs:
    """The inputs under ``root``, with the ``sitecustomize`` in ``root/site``."""
    from recorder.batch import run_batch
    from recorder.config import RecordConfig

    (root / "site").mkdir()
    (root / "site" / "sitecustomize.py").write_text(SITECUSTOMIZE, encoding="utf-8")
    log = root / "logs" / "trial_0000.mcap"
    log.parent.mkdir()
    write_trial_log(log, seconds=3.0)
    cut = root / "cut" / "trial_0003.mcap"
    cut.parent.mkdir()
    write_trial_log(cut, seconds=3.0, close=False)
    raw = root / "raw"
    cfg = RecordConfig(
        out=raw, rig="sim", trials=2, seed=1, fill_to_ml=60, flow_ml_s=15, hold_s=0.5,
        quiet=True, camera=False,
    )  # fmt: skip
    assert not run_batch(cfg).error
    return Inputs(
        root=root,
        model=tiny_checkpoint(root, modality="tactile", task="reg"),
        log=log,
        raw=raw,
        cut=cut.with_name(f".{cut.name}.partial"),
        dataset=write_dataset(root / "dataset", n_trials=4, pairs_per_trial=6, image_size=24),
        preset=write_tiny_preset(root / "preset.toml"),
    )


Args = Callable[[Inputs, Path], list[str | Path]]


def fill(*extra: str) -> Args:
    def args(i: Inputs, out: Path) -> list[str | Path]:
        return ["--model", i.model, "--target-ml", "60", "--runs", "3", "--out", out, *extra]

    return args


def record(*extra: str) -> Args:
    def args(i: Inputs, out: Path) -> list[str | Path]:
        return ["--out", out, "--trials", "2", "--seed", "3", "--hold-s", "0.5", *extra]

    return args


def train(i: Inputs, out: Path) -> list[str | Path]:
    return [
        i.dataset, "--out", out / "run", "--preset", i.preset, "--modality", "tactile",
        "--task", "reg", "--folds", "2", "--tactile", "raw", "--threads", "1", "-q",
    ]  # fmt: skip


ALL: dict[str, Args] = {
    "vt-label": lambda i, out: [i.raw, "--out", out / "dataset", "-q", "-j", "1"],
    "vt-check": lambda i, out: [i.log],
    "vt-recover": lambda i, out: [i.cut, "--out", out / "recovered.mcap"],
    "vt-replay": lambda i, out: [
        i.log,
        "--model",
        i.model,
        "--out",
        out / "est.mcap",
        "--json",
        out / "summary.json",
        "-q",
    ],
    "vt-view": lambda i, out: [i.log, "--rerun", out / "view.rrd", "-q"],
    "vt-export": lambda i, out: [i.dataset, "--format", "lerobot", "--out", out / "lerobot", "-q"],
    "vt-train": train,
    "vt-eval": lambda i, out: [i.dataset, "--model", i.model, "-q"],
    "vt-fill": fill(),
    "vt-record": record("-q", "--no-camera"),
}
"""Every command, on a small input."""


@dataclass(frozen=True)
class Moment:
    """``pause``: a ``sitecustomize`` pause (``exit``, ``import:MODULE``, ``open:PATH``);
    ``line``: a stdout line starting so; ``file``: a file under the output folder."""

    pause: str = ""
    line: str = ""
    file: str = ""
    after_s: float = 0.0
    pause_s: float = 30.0
    """How long the pause holds (the test interrupts it long before); 0: none, a mark."""


def interrupt(
    prog: str, args: list[str | Path], moment: Moment, *, site: Path, out: Path
) -> tuple[int, list[str], str]:
    """Run ``prog``, SIGINT at ``moment``; (exit code, stderr lines from the moment on without
    the pause's line, stdout)."""
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(site), *filter(None, [os.environ.get("PYTHONPATH")])]),
        "PYTHONUNBUFFERED": "1",
        "VT_TEST_PARENT": str(os.getpid()),
        "VT_TEST_PAUSE_AT": moment.pause,
        "VT_TEST_PAUSE_S": str(moment.pause_s),
    }
    proc = subprocess.Popen(
        [str(BIN / prog), *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    lines: queue.Queue[tuple[str, str]] = queue.Queue()

    def read(name: str, stream: object) -> None:
        for line in stream:  # type: ignore[attr-defined]
            lines.put((name, line))
        lines.put((name, ""))

    readers = [
        threading.Thread(target=read, args=(name, stream), daemon=True)
        for name, stream in (("out", proc.stdout), ("err", proc.stderr))
    ]
    for r in readers:
        r.start()
    err: list[str] = []
    out_text: list[str] = []
    before = 0
    deadline = time.monotonic() + 120
    try:
        while True:
            assert time.monotonic() < deadline, f"{prog}: the moment {moment} never came"
            if moment.file and (out / moment.file).exists():
                break
            try:
                name, line = lines.get(timeout=0.01)
            except queue.Empty:
                assert proc.poll() is None or not lines.empty(), (
                    f"{prog} ended before {moment}: {proc.returncode}, {''.join(err)}"
                )
                continue
            (err if name == "err" else out_text).append(line)
            if (name == "err" and moment.pause and line.startswith(MARK)) or (
                name == "out" and moment.line and line.startswith(moment.line)
            ):
                break
            assert line or moment.file, f"{prog} closed its {name} before {moment}: {err}"
        before = len(err)
        time.sleep(moment.after_s)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    for r in readers:
        r.join(timeout=10)
    for stream in (proc.stdout, proc.stderr):
        assert stream is not None
        stream.close()
    while not lines.empty():
        name, line = lines.get()
        (err if name == "err" else out_text).append(line)
    after = [x.rstrip("\n") for x in err[before:] if x and not x.startswith(MARK)]
    return proc.returncode, after, "".join(out_text)


def temporary(root: Path, before: set[Path]) -> list[Path]:
    """New paths under ``root`` with a temporary name (hidden, ``.tmp-``, ``.partial``,
    ``.reserve``); a folder's lock file is not one."""
    found = []
    for path in root.rglob("*"):
        name = path.name
        hidden = name.startswith(".") and not name.endswith(".lock")
        if path not in before and (hidden or ".tmp-" in name or name.endswith(".reserve")):
            found.append(path)
    return found


def check_interrupted(prog: str, moment: Moment, inputs: Inputs, args: Args, tmp: Path) -> str:
    out = tmp / "out"
    out.mkdir()
    before = set(inputs.root.rglob("*"))
    code, after, _ = interrupt(prog, args(inputs, out), moment, site=inputs.root / "site", out=out)
    where = f"{prog} at {moment}"
    assert code == 130, f"{where}: exit {code}, stderr {after}"
    assert len(after) == 1 and "interrupted" in after[0], f"{where}: stderr {after}"
    assert after[0].startswith(f"{prog}: "), f"{where}: {after}"
    assert "Traceback" not in after[0], f"{where}: {after}"
    assert not temporary(tmp, set()), f"{where}: {temporary(tmp, set())}"
    assert not temporary(inputs.root, before), f"{where}: {temporary(inputs.root, before)}"
    for log in out.rglob("*.mcap"):
        open_log(log)  # closed: its summary and footer are there
    return after[0]


FINISHED = "interrupted after it had finished (its exit code was "
"""The line of a Ctrl-C once the command is over (:meth:`schemas.cli_exit.Ending.finished`)."""
