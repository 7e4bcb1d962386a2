"""vt-label's per-trial lines: n/N trials, pairs/s and the time left."""

from __future__ import annotations

import re
from pathlib import Path

from labeling.config import LabelConfig
from labeling.export import LabelProgress, label_dataset
from tests.labeling.expect import write_dataset_logs


class _SteppedClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_rate_and_eta_from_a_clock() -> None:
    clock = _SteppedClock()
    progress = LabelProgress(4, clock=clock)
    clock.now += 10.0
    progress.finished(500)
    assert progress.prefix() == "[1/4]"
    assert progress.suffix() == "50 pairs/s, ETA 30s"
    clock.now += 110.0
    progress.finished()  # a skipped log: no pairs, but its time
    assert progress.prefix() == "[2/4]"
    assert progress.suffix() == "4 pairs/s, ETA 2m00s"
    progress.finished(100)
    progress.finished(100)
    assert progress.suffix().endswith("ETA 0s")


def test_each_trial_line_names_its_place_rate_and_eta(tmp_path: Path) -> None:
    raw, synths = write_dataset_logs(tmp_path / "raw")
    lines: list[str] = []
    report = label_dataset([raw], out=tmp_path / "ds", config=LabelConfig(), on_trial=lines.append)
    n = len(synths)
    assert len(report.labeled) == n and len(lines) == n
    places = [re.match(r"\[(\d+)/(\d+)\] ", line) for line in lines]
    assert [(int(m[1]), int(m[2])) for m in places if m] == [(i, n) for i in range(1, n + 1)]
    for line in lines:
        assert line.startswith("[") and f"/{n}] " in line
        assert re.search(r"; \d+ pairs/s, ETA \d+(m\d\ds|s)$", line), line
    # a rerun labels nothing again, so it prints no trial line
    again: list[str] = []
    label_dataset([raw], out=tmp_path / "ds", config=LabelConfig(), on_trial=again.append)
    assert again == []
