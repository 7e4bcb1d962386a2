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
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from recorder.batch import BATCH_FILE, LOCK_NAME
from recorder.cli import record_main
from tests.support.training import write_dataset

TINY_PRESET = """\
base = "cpu"
input_size = 16
epochs = 2
batch_size = 8
frames_per_trial = 4
eval_frames_per_trial = "all"
bf16_cpu = false
num_workers = 0
"""


def _limited(main: str, limit: int, *args: str | Path) -> subprocess.CompletedProcess[str]:
    """Run the command's ``main`` in a child whose files may not grow past ``limit`` bytes."""
    module, func = main.rsplit(".", 1)
    code = (
        "import resource, sys\n"
        f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))\n"
        f"from {module} import {func}\n"
        f"sys.exit({func}(sys.argv[1:]))\n"
    )
    return subprocess.run(
        [sys.executable, "-c", code, *map(str, args)],
        capture_output=True,
        text=True,
        timeout=120,
    )


def _one_line(code: int, err: str, *needles: str) -> None:
    assert code == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.strip().splitlines() if " epoch " not in line]
    lines = [line for line in lines if not line.startswith("reference ")]
    assert len(lines) == 1, lines
    for needle in needles:
        assert needle in lines[0], lines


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
    res = _limited("recorder.cli.record_main", 64, "--out", out, "-q", "--hold", "0")
    _one_line(res.returncode, res.stderr, str(out / BATCH_FILE), "File too large")
    assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]  # no batch.json, no temporary


def test_disk_full_vt_record_resume_keeps_the_recorded_trials(tmp_path: Path) -> None:
    out = tmp_path / "raw"
    assert record_main(["--out", str(out), "-q", "--hold", "0"]) == 0
    before = {p.name: _sha(p) for p in out.iterdir() if p.is_file()}
    res = _limited("recorder.cli.record_main", 64, "--out", out, "-q", "--resume", "--trials", "2")
    _one_line(res.returncode, res.stderr, str(out))
    after = {p.name: _sha(p) for p in out.iterdir() if p.is_file()}
    assert after == before, "a trial or batch.json changed, or something was left behind"


# -- vt-train -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(
        tmp_path_factory.mktemp("full-ds") / "ds", n_trials=4, pairs_per_trial=4, image_size=24
    )


def train_argv(dataset: Path, run: Path, preset: Path, *extra: str) -> list[str]:
    return [
        str(dataset),
        "--out",
        str(run),
        "--preset",
        str(preset),
        "--modality",
        "tactile",
        "--task",
        "reg",
        "--folds",
        "2",
        "--tactile",
        "raw",
        "--threads",
        "1",
        *extra,
    ]


def fail_at_curves(dataset: Path, run: Path, preset: Path) -> subprocess.CompletedProcess[str]:
    """A vt-train whose files may not exceed 40 kB: every record, fold file and the tiny
    tactile checkpoint fit, the training curves (~50 kB PNG) do not."""
    return _limited("training.cli.main", 40_000, *train_argv(dataset, run, preset))


def test_disk_full_vt_train_writing_curves_png(dataset: Path, tmp_path: Path) -> None:
    from training.cli import main as train_main

    preset = tmp_path / "tiny.toml"
    preset.write_text(TINY_PRESET)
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
