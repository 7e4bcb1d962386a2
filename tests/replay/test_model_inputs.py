"""``--model`` given the wrong kind of input: a trial log says it is one, a run folder names the
checkpoints inside it; one line and exit 2 in vt-replay, vt-fill and vt-eval."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import pytest

from replay.cli import replay_main
from replay.eval_cli import main as eval_main
from replay.fill_cli import fill_main
from tests.support.labels import write_trial

Command = Callable[[Sequence[str]], int]


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("logs") / "fill.mcap"
    write_trial(path, trial_id="fill", scenario="fill", volume_ml=0.0)
    return path


def _argv(command: str, model: Path, log: Path, tmp: Path) -> list[str]:
    if command == "vt-replay":
        return [str(log), "--model", str(model)]
    if command == "vt-fill":
        return ["--model", str(model), "--target-ml", "40", "--out", str(tmp / "fills")]
    (tmp / "dataset").mkdir(exist_ok=True)
    return [str(tmp / "dataset"), "--model", str(model)]


COMMANDS: dict[str, Command] = {
    "vt-replay": replay_main,
    "vt-fill": fill_main,
    "vt-eval": eval_main,
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_a_trial_log_as_model_says_it_is_a_trial_log(
    command: str, log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert COMMANDS[command](_argv(command, log, log, tmp_path)) == 2
    err = capsys.readouterr().err
    assert err == (
        f"{command}: error: {log}: is a trial log (MCAP), not a checkpoint; pass a model.ckpt "
        "from vt-train (RUN/<variant>/model.ckpt)\n"
    )
    assert not (tmp_path / "fills").exists()


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_a_run_folder_as_model_names_its_checkpoints(
    command: str, log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "runs" / "cpu"
    for variant in ("tactile-multi", "fused-multi"):
        (run / variant).mkdir(parents=True)
        (run / variant / "model.ckpt").write_bytes(b"")
    (run / "table.md").write_text("")
    assert COMMANDS[command](_argv(command, run, log, tmp_path)) == 2
    err = capsys.readouterr().err
    assert err == (
        f"{command}: error: {run}: is a folder, not a checkpoint; pass one of its checkpoints: "
        f"{run}/fused-multi/model.ckpt, {run}/tactile-multi/model.ckpt\n"
    )
    # The folder above the run: one level deeper still.
    assert COMMANDS[command](_argv(command, run.parent, log, tmp_path)) == 2
    assert f"pass one of its checkpoints: {run}/fused-multi/model.ckpt" in capsys.readouterr().err


def test_a_folder_without_checkpoints_says_so(
    log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert replay_main([str(log), "--model", str(tmp_path)]) == 2
    assert capsys.readouterr().err == (
        f"vt-replay: error: {tmp_path}: is a folder and holds no model.ckpt; pass a model.ckpt "
        "from vt-train (RUN/<variant>/model.ckpt)\n"
    )


def test_many_checkpoints_are_counted(
    log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for i in range(8):
        (tmp_path / f"v{i}").mkdir()
        (tmp_path / f"v{i}" / "model.ckpt").write_bytes(b"")
    assert replay_main([str(log), "--model", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.endswith(f"{tmp_path}/v5/model.ckpt, ... (8 in all)\n") and err.count("\n") == 1
