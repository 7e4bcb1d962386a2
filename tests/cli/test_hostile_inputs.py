"""Endless and hostile inputs through the real commands' main functions: a log, a dataset
manifest, a rig config, a batch or run record that is a FIFO, a symlink to /dev/zero or a
directory is refused before it is read (a reader that read "all of it" would hang or fill the
memory); each case is its own test, named after the bug it guards, and ends in one line and
exit code 2, never a traceback."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from labeling.cli import main as label_main
from recorder.batch import BATCH_FILE
from recorder.cli import check_main, record_main, recover_main
from replay.cli import replay_main
from tests.support.errors import ENDLESS, assert_one_line_error, make_fifo
from tests.support.logs import write_trial_log
from tests.support.training import one_thread, write_dataset  # noqa: F401 (autouse fixture)
from training.cli import main as train_main


@pytest.fixture(scope="module")
def good_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("hostile-inputs") / "trial_0000.mcap"
    write_trial_log(path, seconds=2.0)
    return path


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(
        tmp_path_factory.mktemp("hostile-ds") / "ds", n_trials=3, pairs_per_trial=3, image_size=24
    )


@dataclass(frozen=True)
class _Refusal:
    """A command given an endless input where it expects a file."""

    where: str
    """The input's path under the test's folder."""
    main: Callable[[list[str]], int]
    argv: Callable[[Path, Path], list[str]]
    """(the input, the test's folder) -> the command line."""
    leaves_no: str = ""
    """A path under the test's folder that the refused command must not create."""


REFUSALS: dict[str, _Refusal] = {
    "log_refused_by_vt_recover": _Refusal(
        ".trial_0000.mcap.partial", recover_main, lambda path, _tmp: [str(path)]
    ),
    "log_refused_by_vt_replay": _Refusal(
        "trial_0000.mcap",
        replay_main,
        lambda path, tmp: [str(path), "--model", str(tmp / "model.ckpt")],
    ),
    "rig_config_refused_by_vt_record": _Refusal(
        "rig.toml",
        record_main,
        lambda path, tmp: ["--rig", "sim", "--config", str(path), "--out", str(tmp / "raw")],
        leaves_no="raw",
    ),
    "batch_file_refused_by_vt_record_resume": _Refusal(
        f"raw/{BATCH_FILE}",
        record_main,
        lambda path, _tmp: ["--out", str(path.parent), "--resume", "-q"],
    ),
}


@pytest.mark.parametrize("kind", sorted(ENDLESS))
@pytest.mark.parametrize("case", sorted(REFUSALS))
def test_endless_input(
    case: str, kind: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    refusal = REFUSALS[case]
    path = tmp_path / refusal.where
    path.parent.mkdir(parents=True, exist_ok=True)
    ENDLESS[kind](path)
    assert_one_line_error(refusal.main(refusal.argv(path, tmp_path)), capsys.readouterr().err, path)
    if refusal.leaves_no:
        assert not (tmp_path / refusal.leaves_no).exists()


# -- trial logs ---------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", sorted(ENDLESS))
def test_endless_input_log_refused_by_vt_check(
    kind: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "trial_0000.mcap"
    ENDLESS[kind](path)
    code = check_main([str(path)])
    out = capsys.readouterr()
    assert code == 2 and "Traceback" not in out.out + out.err
    verdict, totals = out.out.strip().splitlines()
    assert "UNREADABLE" in verdict and "not a regular file" in verdict
    assert totals.startswith("vt-check: 1 log checked: 0 ok, 0 with problems, 1 unreadable")


@pytest.mark.parametrize("kind", ["fifo", "symlink_to_dev_zero"])
def test_endless_input_log_named_to_vt_label_is_refused(
    kind: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "trial_0000.mcap"
    ENDLESS[kind](path)
    code = label_main([str(path), "--out", str(tmp_path / "ds"), "-q"])
    assert_one_line_error(code, capsys.readouterr().err, path)
    assert not (tmp_path / "ds").exists()


def test_endless_input_log_in_a_folder_is_not_read_by_vt_label(
    good_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    raw = tmp_path / "raw"
    raw.mkdir()
    shutil.copy(good_log, raw / "trial_0000.mcap")
    make_fifo(raw / "trial_0001.mcap")
    (raw / "trial_0002.mcap").symlink_to("/dev/zero")
    code = label_main([str(raw), "--out", str(tmp_path / "ds"), "-q"])
    out = capsys.readouterr()
    assert code in (0, 1) and "Traceback" not in out.err, out.err
    assert "1 trials" in out.out, out.out


# -- datasets and runs --------------------------------------------------------------------------


@pytest.mark.parametrize("kind", sorted(ENDLESS))
def test_endless_input_dataset_manifest_refused_by_vt_train(
    kind: str, dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    (ds / "manifest.json").unlink()
    ENDLESS[kind](ds / "manifest.json")
    code = train_main([str(ds), "--out", str(tmp_path / "run"), "--tactile", "raw"])
    assert_one_line_error(code, capsys.readouterr().err, ds / "manifest.json")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("kind", ["fifo", "symlink_to_dev_zero"])
def test_endless_input_dataset_trial_file_refused_by_vt_train(
    kind: str, dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    victim = sorted((ds / "trials").glob("*.parquet"))[0]
    victim.unlink()
    ENDLESS[kind](victim)
    code = train_main([str(ds), "--out", str(tmp_path / "run"), "--tactile", "raw"])
    err = capsys.readouterr().err
    assert_one_line_error(code, err, victim.name)
    # a FIFO is refused as such; the symlink already as pointing out of the dataset folder
    assert "not a regular file" in err or "not a file inside the dataset folder" in err


@pytest.mark.parametrize("kind", sorted(ENDLESS))
def test_endless_input_run_record_refused_by_vt_train(
    kind: str, dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    run.mkdir()
    ENDLESS[kind](run / "run.json")
    argv = [str(dataset), "--out", str(run), "--tactile", "raw", "--threads", "1"]
    code = train_main([*argv, "--modality", "tactile", "--task", "reg", "--folds", "2"])
    assert_one_line_error(code, capsys.readouterr().err, run)


# -- recording ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "content",
    ["[1, 2]", '"a string"', "{not json", '{"seed": 1, "volume": 3}', "\udcff"],
    ids=["a_list", "a_string", "not_json", "unknown_key", "not_utf8"],
)
def test_a_damaged_batch_file_isassert_one_line_error(
    content: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "raw"
    out.mkdir()
    (out / BATCH_FILE).write_bytes(content.encode("utf-8", "surrogateescape"))
    code = record_main(["--out", str(out), "--resume", "-q"])
    assert_one_line_error(code, capsys.readouterr().err, out / BATCH_FILE)
