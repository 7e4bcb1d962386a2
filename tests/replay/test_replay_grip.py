"""The grip force a model reads is the same in the dataset, the replay and the closed loop."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from labeling.cli import main as label_main
from replay.player import play
from schemas import topics as T
from schemas.grip import GRIP_WINDOW_S, grip_window_means
from schemas.log import open_log


@pytest.fixture(scope="module")
def dataset(fill_log: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("grip") / "dataset"
    assert label_main([str(fill_log.parent), "--out", str(out), "-q"]) == 0
    return out


def test_the_replay_reads_the_grip_force_the_labeler_stored(fill_log: Path, dataset: Path) -> None:
    (part,) = sorted((dataset / "trials").glob("*.parquet"))
    table = pq.read_table(part, columns=["log_time_ns", "grip_force_n"])
    stored = dict(
        zip(table["log_time_ns"].to_pylist(), table["grip_force_n"].to_pylist(), strict=True)
    )
    steps = {
        s.time_ns: s.grip_force_n
        for _, s in play(open_log(fill_log), grip_window_s=GRIP_WINDOW_S)
        if s is not None
    }
    assert len(stored) > 20
    got = np.array([steps[t] for t in stored], dtype=np.float32)
    np.testing.assert_array_equal(got, np.array(list(stored.values()), dtype=np.float32))


def test_the_stored_grip_force_is_the_window_mean_not_the_newest_reading(
    fill_log: Path, dataset: Path
) -> None:
    log = open_log(fill_log)
    grip = [(m.log_time_ns, m.message.force_n) for m in log.messages([T.GRIPPER_STATE])]
    times = np.array([t for t, _ in grip], dtype=np.int64)
    forces = np.array([f for _, f in grip], dtype=np.float64)
    (part,) = sorted((dataset / "trials").glob("*.parquet"))
    table = pq.read_table(part, columns=["log_time_ns", "grip_force_n"])
    at = np.asarray(table["log_time_ns"].to_pylist(), dtype=np.int64)
    stored = np.asarray(table["grip_force_n"].to_pylist(), dtype=np.float32)
    mean = grip_window_means(times, forces, at, GRIP_WINDOW_S).astype(np.float32)
    newest = grip_window_means(times, forces, at, 0.0).astype(np.float32)
    np.testing.assert_array_equal(stored, mean)
    assert (stored != newest).mean() > 0.5
