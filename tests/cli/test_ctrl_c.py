"""Ctrl-C at any moment is the same in every command: exit 130, one line on stderr and no
traceback, every output closed or absent (nothing left under a temporary name).

Each command runs as its console script, and SIGINT reaches it at a chosen moment
(:mod:`tests.cli.ctrl_c_harness`): at start-up (as the console script starts to import the
command's module, with numpy, torch, polars... still to load), as it loads (a module it
imports, or a file it opens, first), mid-work, between trials or fills, while it writes its
summary, and at exit.

Before the console script runs (the interpreter's own start, a few hundredths of a second)
nothing of ours can take the signal (:mod:`schemas.launch`); no moment here is in that time.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import make_reader

from schemas.launch import COMMANDS as ENTRY_POINTS
from schemas.log import open_log
from tests.cli.ctrl_c_harness import (
    ALL,
    FINISHED,
    Args,
    Inputs,
    Moment,
    check_interrupted,
    fill,
    make_inputs,
    record,
    train,
)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> Inputs:
    return make_inputs(tmp_path_factory.mktemp("ctrl-c"))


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


# recorder.writer.publish_no_clobber and replay.views' close hold a Ctrl-C until the closed
# file has its one name (schemas.cli_exit.sigint_held): the pause at the link lasts 2 s.
PUBLISHED = ("vt-replay publishing its log", "vt-view publishing its recording")

WORK_MOMENTS: dict[str, tuple[str, Moment, Args]] = {
    "vt-replay mid-replay": (
        "vt-replay",
        Moment(file=".est.mcap.partial", after_s=0.5),
        lambda i, out: [*ALL["vt-replay"](i, out), "--realtime"],
    ),
    "vt-replay publishing its log": (
        "vt-replay",
        Moment(pause="os.link:.est.mcap.partial", pause_s=2.0),  # held until published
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
        Moment(pause="os.link:.view.rrd.partial", pause_s=2.0),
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
    sorted(WORK_MOMENTS),
)
def test_ctrl_c_mid_work(when: str, inputs: Inputs, tmp_path: Path) -> None:
    prog, moment, args = WORK_MOMENTS[when]
    line = check_interrupted(prog, moment, inputs, args, tmp_path)
    assert FINISHED not in line
    out = tmp_path / "out"
    if when in PUBLISHED:  # closed and published, nothing left under a hidden name
        assert not [p for p in out.rglob("*") if p.name.endswith(".partial")]
        for log in out.rglob("*.mcap"):
            with log.open("rb") as f:
                assert make_reader(f).get_summary() is not None
    elif when != "vt-replay writing the summary":  # the estimates' log is closed by then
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
