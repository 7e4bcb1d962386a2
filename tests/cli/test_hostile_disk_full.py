"""A full disk through the real commands: vt-record writing batch.json and vt-train writing
curves.png end with one line and exit code 2, and nothing already written is lost.

Two ways to make writes fail for real: a small tmpfs filled to 0 bytes free (needs the right to
mount; skipped otherwise), and ``RLIMIT_FSIZE`` in a child process, which makes any write past
the limit fail with EFBIG (the child's stderr is a pipe, which the limit does not cover).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from recorder.batch import BATCH_FILE, LOCK_NAME
from recorder.cli import record_main
from tests.support.errors import assert_one_line_error
from tests.support.train_cli import fail_at_curves, limited_run, train_argv, write_tiny_preset
from tests.support.training import write_dataset


def _one_line(code: int, err: str, *needles: object) -> None:
    """vt-train prints its progress on stderr too (epoch bars, reference scores, the models done
    with the job's ETA): those lines do not count."""
    assert_one_line_error(
        code,
        err,
        *needles,
        keep=lambda line: " epoch " not in line and not line.startswith(("reference ", "models ")),
    )


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# -- vt-record ----------------------------------------------------------------------------------


@contextlib.contextmanager
def _full_tmpfs(where: Path) -> Iterator[Path]:
    """A 256 KiB tmpfs at ``where``, filled until 0 bytes are free."""
    where.mkdir()
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(where)],
        capture_output=True,
        text=True,
    )
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({res.stderr.strip() or res.returncode})")
    try:
        with contextlib.suppress(OSError), open(where / "fill", "wb", buffering=0) as f:
            while True:
                f.write(b"\0" * 4096)
        yield where
    finally:
        subprocess.run(["umount", str(where)], check=False)


def test_disk_full_vt_record_with_0_bytes_free_writing_batch_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with _full_tmpfs(tmp_path / "mnt") as mnt:
        out = mnt / "raw"
        code = record_main(["--out", str(out), "-q", "--hold", "0"])
        err = capsys.readouterr().err
        _one_line(code, err, "No space left on device")
        if out.exists():
            assert sorted(p.name for p in out.iterdir()) in ([], [LOCK_NAME])


def test_disk_full_vt_record_writing_batch_json_efbig(tmp_path: Path) -> None:
    out = tmp_path / "raw"
    res = limited_run("recorder.cli.record_main", 64, "--out", out, "-q", "--hold", "0")
    _one_line(res.returncode, res.stderr, str(out / BATCH_FILE), "File too large")
    assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]  # no batch.json, no temporary


def test_disk_full_vt_record_resume_keeps_the_recorded_trials(tmp_path: Path) -> None:
    out = tmp_path / "raw"
    assert record_main(["--out", str(out), "-q", "--hold", "0"]) == 0
    before = {p.name: _sha(p) for p in out.iterdir() if p.is_file()}
    res = limited_run(
        "recorder.cli.record_main", 64, "--out", out, "-q", "--resume", "--trials", "2"
    )
    _one_line(res.returncode, res.stderr, str(out))
    after = {p.name: _sha(p) for p in out.iterdir() if p.is_file()}
    assert after == before, "a trial or batch.json changed, or something was left behind"


# -- vt-train -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(
        tmp_path_factory.mktemp("full-ds") / "ds", n_trials=4, pairs_per_trial=4, image_size=24
    )


@pytest.mark.slow
def test_disk_full_vt_train_writing_curves_png(dataset: Path, tmp_path: Path) -> None:
    from training.cli import main as train_main

    preset = write_tiny_preset(tmp_path / "tiny.toml")
    run = tmp_path / "run"
    res = fail_at_curves(dataset, run, preset)
    _one_line(res.returncode, res.stderr, str(run / "tactile-reg" / "curves.png"), "too large")
    record = json.loads((run / "run.json").read_text())
    assert record["status"] == "failed" and "curves.png" in record["error"]
    ckpt = run / "tactile-reg" / "model.ckpt"
    kept = {p: _sha(p) for p in run.rglob("*") if p.is_file() and p.name != "run.json"}
    assert ckpt in kept and not list(run.rglob(".*tmp*")), "a temporary was left behind"
    # the same command once there is room resumes: nothing written before is redone or lost
    assert train_main(train_argv(dataset, run, preset)) == 0
    assert all(_sha(p) == sha for p, sha in kept.items())
    assert (run / "tactile-reg" / "curves.png").read_bytes()[:4] == b"\x89PNG"
    assert json.loads((run / "run.json").read_text())["status"] == "finished"
