"""The ``vt-train`` command line of the run-folder and full-disk tests: a preset small enough
for a run of seconds, the argv of a tactile-only run of it, and that run in a child process
whose files may not grow past a limit (``RLIMIT_FSIZE``: any write past it fails with EFBIG;
the child's stderr is a pipe, which the limit does not cover)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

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


def write_tiny_preset(path: Path) -> Path:
    """:data:`TINY_PRESET` as a preset file at ``path``."""
    path.write_text(TINY_PRESET, encoding="utf-8")
    return path


def limited_run(main: str, limit: int, *args: str | Path) -> subprocess.CompletedProcess[str]:
    """Run the command's ``main`` (``module.function``) in a child whose files may not grow
    past ``limit`` bytes."""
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


def train_argv(dataset: Path, run: Path, preset: Path, *extra: str) -> list[str]:
    """A tactile-only regression run of ``preset`` on 2 folds, raw input, one thread."""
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
    return limited_run("training.cli.main", 40_000, *train_argv(dataset, run, preset))
