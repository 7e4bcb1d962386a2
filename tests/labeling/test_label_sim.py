"""vt-label on logs recorded by ``vt-record --rig sim``: the dataset agrees with the simulator."""

from __future__ import annotations

from pathlib import Path

import cv2
import duckdb
import numpy as np
import pyarrow.parquet as pq
import pytest

from labeling.cli import main as label_main
from labeling.contract import read_manifest, volume_to_label
from recorder.cli import record_main
from schemas import topics as T
from schemas.log import open_log
from schemas.vt_liquid_pb2 import TrialEvent

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def raw(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("sim")
    common = ["--rig", "sim", "-q", "--flush-interval", "1"]
    static = ["--out", str(root / "static"), "--trials", "2", "--seed", "1", "--hold", "2"]
    fill = ["--out", str(root / "fill"), "--trials", "1", "--seed", "2", "--fill-to", "60"]
    fill += ["--volume", "10", "--flow", "8", "--hold", "1"]
    assert record_main([*common, *static]) == 0
    assert record_main([*common, *fill]) == 0
    return root


def _stable_tactile(path: Path, settle_ns: int) -> tuple[list[int], np.ndarray, np.ndarray]:
    """From the log alone: tactile times in the stable window, and the ground-truth series."""
    log = open_log(path)
    phases = [
        (m.log_time_ns, m.message.phase)
        for m in log.messages([T.EVENTS])
        if m.message.kind == TrialEvent.PHASE
    ]
    start = next(t for t, p in phases if p in ("hold", "fill")) + settle_ns
    end = next(t for t, p in phases if p == "release")

    def phase_at(t: int) -> str:
        return [p for pt, p in phases if pt <= t][-1]

    tactile = [
        m.log_time_ns
        for m in log.messages([T.TACTILE])
        if start <= m.log_time_ns < end and phase_at(m.log_time_ns) in ("hold", "fill")
    ]
    truth = [(m.log_time_ns, m.message.volume_ml) for m in log.messages([T.GROUND_TRUTH])]
    return tactile, np.array([t for t, _ in truth]), np.array([v for _, v in truth])


@pytest.mark.parametrize("settle_s", [0.0, 0.5])
def test_sim_dataset_matches_the_simulator(raw: Path, tmp_path: Path, settle_s: float) -> None:
    # Trial ids carry their batch (sim-static-s1-0000, sim-fill-s2-0000): both batches label
    # into one dataset.
    out = tmp_path / "dataset"
    args = [str(raw / "static"), str(raw / "fill"), "--out", str(out), "-q"]
    assert label_main([*args, "--settle-s", str(settle_s)]) == 0
    manifest = read_manifest(out)
    assert len(manifest.trials) == 3
    assert sorted(e.scenario for e in manifest.trials) == ["fill", "static", "static"]
    _check_against_log(out, settle_s)


def _approach_baseline(path: Path) -> tuple[int, np.ndarray]:
    """From the log alone: the tactile frames before the first phase after ``approach``, and
    their per-channel median."""
    log = open_log(path)
    phases = [
        (m.log_time_ns, m.message.phase)
        for m in log.messages([T.EVENTS])
        if m.message.kind == TrialEvent.PHASE
    ]
    start = next(t for t, p in phases if p == "approach")
    end = next(t for t, p in phases if p != "approach")
    frames = [
        list(m.message.flux_ut) for m in log.messages([T.TACTILE]) if start <= m.log_time_ns < end
    ]
    return len(frames), np.median(np.array(frames, np.float64), axis=0).astype(np.float32)


def _check_against_log(out: Path, settle_s: float) -> None:
    manifest = read_manifest(out)
    for entry in manifest.trials:
        log_path = (out / entry.source_log).resolve()
        n_approach, baseline = _approach_baseline(log_path)
        assert entry.counts["baseline_frames"] == n_approach >= 5
        stable, truth_ns, truth_ml = _stable_tactile(log_path, round(settle_s * 1e9))
        # Pairs = tactile frames of the hold/fill phases (after the settle time) - unpaired.
        assert entry.n_pairs == len(stable) - entry.n_unpaired
        assert entry.n_pairs + entry.n_unpaired + entry.n_filtered == entry.n_tactile
        table = pq.read_table(out / entry.file).to_pydict()
        assert np.array_equal(
            np.array(table["tactile_baseline_ut"], np.float32),
            np.broadcast_to(baseline, (entry.n_pairs, 27)),
        )
        times = np.array(table["log_time_ns"])
        assert set(times.tolist()) <= set(stable)
        assert len(set(times.tolist())) == len(times)
        t0 = truth_ns[0]
        want = np.interp(times - t0, truth_ns - t0, truth_ml)
        assert np.array(table["volume_ml"]) == pytest.approx(want, abs=1e-9)
        assert set(table["volume_source"]) == {"simulator"}
        assert table["label"] == [volume_to_label(v, 150.0) for v in table["volume_ml"]]
        assert np.all(np.abs(np.array(table["image_time_ns"]) - times) <= 50_000_000)
        if entry.scenario == "fill":
            assert table["volume_ml"][-1] > table["volume_ml"][0] + 20  # the cup filled
            assert len(set(table["label"])) >= 3
        image = cv2.imdecode(np.frombuffer(table["image_jpeg"][0], np.uint8), cv2.IMREAD_COLOR)
        assert image is not None and image.shape == (256, 256, 3)
    con = duckdb.connect()
    n, trials = con.execute(
        f"SELECT count(*), count(DISTINCT trial_id) FROM read_parquet('{out}/trials/*.parquet')"
    ).fetchone()  # type: ignore[misc]
    assert (n, trials) == (manifest.n_pairs, len(manifest.trials))


def test_sim_dataset_reruns_byte_identical(raw: Path, tmp_path: Path) -> None:
    first, second = tmp_path / "a", tmp_path / "b"
    assert label_main([str(raw / "static"), "--out", str(first), "-q"]) == 0
    assert label_main([str(raw / "static"), "--out", str(second), "-q", "--jobs", "2"]) == 0
    for path in sorted(first.rglob("*")):
        if path.is_file() and not path.name.startswith("."):
            assert path.read_bytes() == (second / path.relative_to(first)).read_bytes(), path
