"""Ctrl-C at any moment is the same in every command: exit 130, one line on stderr and no
traceback, every output closed or absent (nothing left under a temporary name).

Each command runs as its console script, and SIGINT reaches it at a chosen moment: at start-up
(as the console script starts to import the command's module, with numpy, torch, polars...
still to load), as it loads (a module it imports, or a file it opens, first), mid-work,
between trials or fills, while it writes its summary, and at exit. The moments that need a
still point are made one by a ``sitecustomize`` on the child's path (this module's
:data:`SITECUSTOMIZE`): it pauses the command at an audit event (``import`` of a module,
``open`` of a path, ``os.link`` or ``os.rename`` of one) or in an ``atexit`` function
registered before any of the command's own (so it runs last of them), says so on stderr, and
the test interrupts the pause. A pause of no length marks the moment and lets the command go
on (start-up: the signal lands in whatever it imports then). The others wait for a line or a
file.

Before the console script runs (the interpreter's own start, a few hundredths of a second)
nothing of ours can take the signal (:mod:`schemas.launch`); no moment here is in that time.
"""

from __future__ import annotations

import json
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

import pytest

from schemas.launch import COMMANDS as ENTRY_POINTS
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


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> Inputs:
    from recorder.batch import run_batch
    from recorder.config import RecordConfig

    root = tmp_path_factory.mktemp("ctrl-c")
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

COMMANDS: dict[str, Args] = {
    p: a for p, a in ALL.items() if p not in ("vt-fill", "vt-record", "vt-train")
}
"""The commands with one input: interrupted as they load and at exit (vt-fill's, vt-record's
and vt-train's moments have tests of their own)."""

LOADING: dict[str, str] = {
    "vt-label": "open:trial_0000.mcap",
    "vt-check": "open:trial_0000.mcap",
    "vt-recover": "open:trial_0003.mcap.partial",
    "vt-replay": "import:replay.estimator",
    "vt-view": "import:replay.views",
    "vt-export": "open:manifest.json",
    "vt-eval": "import:replay.estimator",
}
"""Where each command of :data:`COMMANDS` is paused as it loads (after its imports at start)."""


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


def _temporary(root: Path, before: set[Path]) -> list[Path]:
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
    assert not _temporary(tmp, set()), f"{where}: {_temporary(tmp, set())}"
    assert not _temporary(inputs.root, before), f"{where}: {_temporary(inputs.root, before)}"
    for log in out.rglob("*.mcap"):
        open_log(log)  # closed: its summary and footer are there
    return after[0]


FINISHED = "interrupted after it had finished (its exit code was "
"""The line of a Ctrl-C once the command is over (:meth:`schemas.cli_exit.Ending.finished`)."""


@pytest.mark.slow
@pytest.mark.parametrize("prog", sorted(ALL))
def test_ctrl_c_at_start_up(prog: str, inputs: Inputs, tmp_path: Path) -> None:
    """The regression of issue 31: SIGINT while the console script imports the command's
    module and what it needs was a KeyboardInterrupt traceback from inside an import."""
    module = ENTRY_POINTS[prog].partition(":")[0]
    line = check_interrupted(
        prog, Moment(pause=f"import:{module}", pause_s=0), inputs, ALL[prog], tmp_path
    )
    assert FINISHED not in line


IN_AN_IMPORT: dict[str, str] = {
    "vt-check": "import:numpy",
    "vt-label": "import:polars",
    "vt-export": "import:pyarrow",
    "vt-view": "import:mcap",
}
"""A heavy module each of these commands' modules imports as it loads (vt-train, vt-fill and
vt-replay import theirs after the options are parsed: their "loading" moments)."""


@pytest.mark.slow
@pytest.mark.parametrize("prog", sorted(IN_AN_IMPORT))
def test_ctrl_c_at_start_up_in_an_import(prog: str, inputs: Inputs, tmp_path: Path) -> None:
    check_interrupted(prog, Moment(pause=IN_AN_IMPORT[prog]), inputs, ALL[prog], tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("prog", sorted(COMMANDS))
@pytest.mark.parametrize("when", ["loading", "exit"])
def test_ctrl_c_as_the_command_loads_and_at_exit(
    prog: str, when: str, inputs: Inputs, tmp_path: Path
) -> None:
    pause = LOADING[prog] if when == "loading" else "exit"
    line = check_interrupted(prog, Moment(pause=pause), inputs, COMMANDS[prog], tmp_path)
    assert (FINISHED in line) == (when == "exit"), line


PUBLISHING = pytest.mark.xfail(
    strict=True,
    reason="issue 31: a Ctrl-C as the closed file is linked to its name leaves it whole under "
    "its hidden name (.NAME.partial, as a crash would) instead of published or removed",
)
"""recorder.writer.publish_no_clobber and replay.views' close have no Ctrl-C handling of their
own between the link and the unlink; the pause makes that instant a still point."""

WORK_MOMENTS: dict[str, tuple[str, Moment, Args]] = {
    "vt-replay mid-replay": (
        "vt-replay",
        Moment(file=".est.mcap.partial", after_s=0.5),
        lambda i, out: [*ALL["vt-replay"](i, out), "--realtime"],
    ),
    "vt-replay publishing its log": (
        "vt-replay",
        Moment(pause="os.link:.est.mcap.partial"),
        ALL["vt-replay"],
    ),
    "vt-replay writing the summary": (
        "vt-replay",
        Moment(pause="open:.summary.json.tmp-"),
        ALL["vt-replay"],
    ),
    "vt-label between trials": (
        "vt-label",
        Moment(pause="open:-0001.parquet.tmp-"),
        ALL["vt-label"],
    ),
    "vt-label writing the manifest": (
        "vt-label",
        Moment(pause="open:.manifest.json.tmp-"),
        ALL["vt-label"],
    ),
    "vt-export writing": (
        "vt-export",
        Moment(pause="open:meta/info.json"),
        ALL["vt-export"],
    ),
    "vt-view publishing its recording": (
        "vt-view",
        Moment(pause="os.link:.view.rrd.partial"),
        ALL["vt-view"],
    ),
    "vt-eval writing the report": (
        "vt-eval",
        Moment(pause="open:.eval.json.tmp-"),
        lambda i, out: [*ALL["vt-eval"](i, out), "--json", out / "eval.json"],
    ),
}


@pytest.mark.slow
@pytest.mark.parametrize(
    "when",
    [pytest.param(w, marks=PUBLISHING) if "publishing" in w else w for w in sorted(WORK_MOMENTS)],
)
def test_ctrl_c_mid_work(when: str, inputs: Inputs, tmp_path: Path) -> None:
    prog, moment, args = WORK_MOMENTS[when]
    line = check_interrupted(prog, moment, inputs, args, tmp_path)
    assert FINISHED not in line
    out = tmp_path / "out"
    if when != "vt-replay writing the summary":  # the estimates' log is closed by then
        assert not [p for p in out.rglob("*") if p.suffix in (".mcap", ".rrd", ".json")]
    if prog == "vt-export":
        assert not (out / "lerobot").exists()
    if prog == "vt-label":
        assert not (out / "dataset" / "manifest.json").exists()


FILL_MOMENTS = {
    "loading": (Moment(pause="import:replay.estimator"), fill()),
    "mid-fill": (Moment(file=".fill_0000.mcap.partial", after_s=0.5), fill("--realtime")),
    "between fills": (Moment(line="[1/3]"), fill()),
    "writing the summary": (
        Moment(pause="open:.summary.json.tmp-"),
        lambda i, out: [*fill()(i, out), "--json", out.with_name("summary.json")],
    ),
    "exit": (Moment(pause="exit"), fill()),
}


@pytest.mark.slow
@pytest.mark.parametrize("when", sorted(FILL_MOMENTS))
def test_ctrl_c_in_vt_fill(when: str, inputs: Inputs, tmp_path: Path) -> None:
    moment, args = FILL_MOMENTS[when]
    line = check_interrupted("vt-fill", moment, inputs, args, tmp_path)
    assert (FINISHED in line) == (when == "exit"), line
    if when == "mid-fill":
        assert "fill_0000.mcap closed as interrupted" in line
        assert open_log(tmp_path / "out" / "fill_0000.mcap").status == "interrupted"
    assert not (tmp_path / "summary.json").exists()


RECORD_MOMENTS = {
    "loading": (Moment(pause="import:recorder.batch"), record("-q", "--no-camera")),
    "mid-trial": (
        Moment(file=".trial_0000.mcap.partial", after_s=0.5),
        record("-q", "--no-camera", "--realtime"),
    ),
    "between trials": (Moment(file="trial_0000.mcap"), record("-q", "--no-camera", "--realtime")),
    "exit": (Moment(pause="exit"), record("-q", "--no-camera")),
}


@pytest.mark.slow
@pytest.mark.parametrize("when", sorted(RECORD_MOMENTS))
def test_ctrl_c_in_vt_record(when: str, inputs: Inputs, tmp_path: Path) -> None:
    moment, args = RECORD_MOMENTS[when]
    line = check_interrupted("vt-record", moment, inputs, args, tmp_path)
    assert (FINISHED in line) == (when == "exit"), line
    if when == "mid-trial":
        assert "closed as interrupted" in line
        assert open_log(tmp_path / "out" / "trial_0000.mcap").status == "interrupted"


TRAIN_MOMENTS = {
    "loading": Moment(pause="import:training.experiment"),
    "between folds": Moment(pause="open:fold1/.metrics.json.tmp-"),
    "writing the table": Moment(pause="open:run/.table.md.tmp-"),
    "writing the curves": Moment(pause="open:.curves.png.tmp-"),
    "at exit": Moment(pause="exit"),
}


@pytest.mark.slow
@pytest.mark.parametrize("when", sorted(TRAIN_MOMENTS))
def test_ctrl_c_in_vt_train(when: str, inputs: Inputs, tmp_path: Path) -> None:
    """Until the run is complete the line says how to resume it; once it is (its table and
    summary written, at exit), it says the run had finished, and nothing is left to resume."""
    line = check_interrupted("vt-train", TRAIN_MOMENTS[when], inputs, train, tmp_path)
    run = tmp_path / "out" / "run"
    if when == "loading":
        assert "run the same command again to resume" in line
        assert not (run / "run.json").exists()
        return
    status = json.loads((run / "run.json").read_text(encoding="utf-8"))["status"]
    if when == "at exit":
        assert line == "vt-train: " + FINISHED + "0)"
        assert status == "finished"
        assert (run / "table.md").is_file()
    else:
        assert "run the same command again to resume" in line
        assert status == "interrupted"
        assert not (run / "table.md").exists() or when == "writing the curves"


def test_once_the_command_is_over_a_ctrl_c_says_it_had_finished(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from schemas.cli_exit import Ending

    ending = Ending("vt-train: interrupted; run the same command again to resume", prog="vt-train")
    ending.finished(1)
    assert ending.interrupted() == 130
    assert capsys.readouterr().err == "vt-train: " + FINISHED + "1)\n"
    cut = Ending("vt-fill: fill_0000.mcap closed as interrupted", prog="vt-fill")
    cut.finished(130)  # the command said already that it was interrupted
    assert cut.line == "vt-fill: fill_0000.mcap closed as interrupted"
