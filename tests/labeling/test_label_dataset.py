"""vt-label end to end on synthetic logs: what the dataset holds, how it reads, how runs repeat."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import cv2
import duckdb
import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labeling.cli import main
from labeling.config import LabelConfig
from labeling.contract import ARROW_SCHEMA, IMAGE_SIZE, read_manifest, trial_files, volume_to_label
from labeling.trial import label_bytes
from tests.labeling.expect import expected_pairs, sha, snapshot, stable_frames, write_dataset_logs
from tests.support.labels import GRIP_COMMAND_N, MS, S, Synth, write_trial

BIN = Path(sys.executable).parent


# -- fixtures ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Synth]]:
    return write_dataset_logs(tmp_path_factory.mktemp("raw"))


@pytest.fixture(scope="module")
def dataset(logs: tuple[Path, dict[str, Synth]], tmp_path_factory: pytest.TempPathFactory) -> Path:
    raw, _ = logs
    out = tmp_path_factory.mktemp("ds") / "dataset"
    assert main([str(raw), "--out", str(out), "-q"]) == 0
    return out


# -- contents ------------------------------------------------------------------------------------


def test_pairs_counts_and_accounting(logs: tuple[Path, dict[str, Synth]], dataset: Path) -> None:
    _, synths = logs
    manifest = read_manifest(dataset)
    assert sorted(e.trial_id for e in manifest.trials) == sorted(synths)
    for entry in manifest.trials:
        synth = synths[entry.trial_id]
        stable = stable_frames(synth)
        pairs = expected_pairs(synth)
        assert entry.n_tactile == len(synth.tactile_ns)
        assert entry.n_pairs == len(pairs) > 0
        assert entry.n_unpaired == len(stable) - len(pairs)
        # Every tactile frame is accounted for exactly once.
        assert entry.n_pairs + entry.n_unpaired + entry.n_filtered == entry.n_tactile
        assert entry.pairing_rate == pytest.approx(len(pairs) / len(stable))
        table = pq.read_table(dataset / entry.file)
        assert table.schema.equals(ARROW_SCHEMA)
        assert table.column("log_time_ns").to_pylist() == [synth.tactile_ns[i] for i, _ in pairs]
        assert table.column("image_time_ns").to_pylist() == [synth.camera_ns[j] for _, j in pairs]
        assert table.column("pair_index").to_pylist() == list(range(len(pairs)))
        tactile = np.array(table.column("tactile_ut").to_pylist(), dtype=np.float32)
        want = np.array([synth.tactile[i] for i, _ in pairs], dtype=np.float32)
        assert np.array_equal(tactile, want)
    gapped = [e for e in manifest.trials if e.rig == "sim"]
    assert all(e.n_unpaired > 0 for e in gapped)  # the camera gap leaves frames unpaired


def test_volumes_labels_and_sources(logs: tuple[Path, dict[str, Synth]], dataset: Path) -> None:
    _, synths = logs
    manifest = read_manifest(dataset)
    for entry in manifest.trials:
        synth = synths[entry.trial_id]
        table = pq.read_table(dataset / entry.file).to_pydict()
        times = np.array(table["log_time_ns"])
        volumes = np.array(table["volume_ml"])
        if entry.rig == "sim":
            assert set(table["volume_source"]) == {"simulator"}
            t0 = synth.truth_ns[0]
            want = np.interp(times - t0, np.array(synth.truth_ns) - t0, synth.truth_ml)
        elif entry.scenario == "static":
            assert set(table["volume_source"]) == {"premeasured"}
            want = np.full(times.shape, 42.0)
        else:
            # The pump integral, rescaled: the scale read 5 % more than the pump delivered.
            assert set(table["volume_source"]) == {"pump_integral"}
            on_ns, off_ns = synth.pump[1][0], synth.pump[2][0]
            pumped = np.clip(times - on_ns, 0, off_ns - on_ns) / S * 10.0
            want = 30.0 + pumped * 1.05
            assert synth.final_ml is not None
            assert volumes.max() == pytest.approx(synth.final_ml)
        assert volumes == pytest.approx(want, abs=1e-9)
        assert table["label"] == [volume_to_label(v, 150.0) for v in volumes]
        assert set(table["scenario"]) == {entry.scenario}
        assert set(table["phase"]) <= {"hold", "fill"}
        assert set(table["grip_force_n"]) == {12.0}
    assert manifest.n_classes == 15
    assert {e.volume_source for e in manifest.trials} == {
        "simulator",
        "premeasured",
        "pump_integral",
    }


def test_slip_pairs_marked(logs: tuple[Path, dict[str, Synth]], dataset: Path) -> None:
    _, synths = logs
    for entry in read_manifest(dataset).trials:
        synth = synths[entry.trial_id]
        table = pq.read_table(dataset / entry.file).to_pydict()
        want = [
            "slip" if any(abs(t - s) <= S // 2 for s in synth.slip_ns) else ""
            for t in table["log_time_ns"]
        ]
        assert table["flags"] == want
        assert entry.counts["slip"] == want.count("slip")
        assert (entry.counts["slip"] > 0) == bool(synth.slip_ns)


def test_commands_in_force_at_each_pair(logs: tuple[Path, dict[str, Synth]], dataset: Path) -> None:
    """1.4: the pump state and the grip command in force at each pair's tactile frame (the
    newest logged at or before it), as the log says."""
    _, synths = logs
    fills = 0
    for entry in read_manifest(dataset).trials:
        synth = synths[entry.trial_id]
        table = pq.read_table(dataset / entry.file).to_pydict()
        on, flow, grip = [], [], []
        for t in table["log_time_ns"]:
            _, pump_on, pump_flow = [p for p in synth.pump if p[0] <= t][-1]
            on.append(pump_on)
            flow.append(pump_flow)
            grip.append([f for gt, f in synth.grip_commands if gt <= t][-1])
        assert table["pump_on"] == on
        assert table["pump_flow_ml_s"] == pytest.approx(flow)
        assert table["grip_command_force_n"] == pytest.approx(grip)
        assert set(grip) == {GRIP_COMMAND_N}  # the stable window lies between close and release
        if entry.scenario == "fill":
            fills += 1
            assert any(on) and not all(on)  # the pump runs during part of the window
            assert all(not o for o, ph in zip(on, table["phase"], strict=True) if ph == "hold")
    assert fills > 0


def test_images_show_the_frame_at_training_size(
    logs: tuple[Path, dict[str, Synth]], dataset: Path
) -> None:
    manifest = read_manifest(dataset)
    assert manifest.image_size == IMAGE_SIZE and manifest.image_fit == "squash"
    for entry in manifest.trials:
        table = pq.read_table(dataset / entry.file, columns=["image_jpeg", "volume_ml"])
        first = table.column("image_jpeg")[0].as_py()
        img = cv2.imdecode(np.frombuffer(first, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape == (*IMAGE_SIZE, 3)
        # The cup (a bright rim around a coloured fill) lies in the central square.
        assert img[:, 96:160].max() > 200


def test_manifest_sources_and_tactile_statistics(
    logs: tuple[Path, dict[str, Synth]], dataset: Path
) -> None:
    raw, _ = logs
    manifest = read_manifest(dataset)
    all_tactile = []
    for entry, path in zip(manifest.trials, trial_files(dataset, manifest), strict=True):
        log = (dataset / entry.source_log).resolve()
        assert log.is_relative_to(raw.resolve()) and sha(log) == entry.sha256
        assert entry.status == "complete" and entry.format_version == manifest.format_version
        all_tactile.append(np.array(pq.read_table(path).column("tactile_ut").to_pylist()))
    values = np.concatenate(all_tactile).astype(np.float64)
    assert manifest.n_pairs == values.shape[0]
    assert np.allclose(manifest.tactile_mean, values.mean(axis=0), rtol=1e-12)
    assert np.allclose(manifest.tactile_std, values.std(axis=0), rtol=1e-9)
    assert len(manifest.tactile_channels) == 27 and manifest.tactile_channels[2] == "t0_bz"
    totals = manifest.counts
    assert totals["pairs"] == manifest.n_pairs
    assert totals["tactile"] == sum(e.n_tactile for e in manifest.trials)


def test_duckdb_reads_the_dataset(dataset: Path) -> None:
    manifest = read_manifest(dataset)
    glob = str(dataset / "trials" / "*.parquet")
    con = duckdb.connect()
    n, trials, mean_v = con.execute(
        f"SELECT count(*), count(DISTINCT trial_id), avg(volume_ml) FROM read_parquet('{glob}')"
    ).fetchone()  # type: ignore[misc]
    assert (n, trials) == (manifest.n_pairs, len(manifest.trials))
    tables = [pq.read_table(p) for p in trial_files(dataset, manifest)]
    volumes = np.concatenate([t.column("volume_ml").to_numpy() for t in tables])
    assert mean_v == pytest.approx(volumes.mean())
    row = con.execute(
        f"SELECT trial_id, pair_index, len(tactile_ut), tactile_ut[3], octet_length(image_jpeg) "
        f"FROM read_parquet('{glob}') ORDER BY trial_id, pair_index LIMIT 1"
    ).fetchone()
    assert row is not None
    first = min(tables, key=lambda t: t.column("trial_id")[0].as_py())
    assert row[:2] == (first.column("trial_id")[0].as_py(), 0)
    assert row[2] == 27
    assert row[3] == pytest.approx(first.column("tactile_ut")[0].as_py()[2])
    assert row[4] == len(first.column("image_jpeg")[0].as_py())


def test_parquet_layout_of_the_jpeg_column(dataset: Path) -> None:
    meta = pq.ParquetFile(next((dataset / "trials").glob("*.parquet"))).metadata
    names = [meta.schema.column(i).path for i in range(meta.num_columns)]
    jpeg = meta.row_group(0).column(names.index("image_jpeg"))
    assert jpeg.compression == "UNCOMPRESSED"
    assert not jpeg.is_stats_set
    assert "PLAIN_DICTIONARY" not in jpeg.encodings and "RLE_DICTIONARY" not in jpeg.encodings
    assert meta.row_group(0).column(names.index("log_time_ns")).is_stats_set


@settings(max_examples=20, deadline=None)
@given(
    drop=st.frozensets(st.integers(0, 80), max_size=60),
    offset_ms=st.integers(0, 99),
    jitter_ms=st.integers(0, 16),
    tolerance_ms=st.sampled_from([5.0, 17.0, 50.0]),
)
def test_every_tactile_frame_paired_once_or_counted(
    drop: frozenset[int], offset_ms: int, jitter_ms: int, tolerance_ms: float
) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        synth = write_trial(
            Path(tmp) / "t.mcap",
            hold_s=1.5,
            image_size=(32, 24),
            camera_drop=drop,
            camera_jitter_ms=jitter_ms,
            tactile_offset_ns=offset_ms * MS,
            seed=offset_ms,
        )
        data = synth.path.read_bytes()
    config = LabelConfig(tolerance_ms=tolerance_ms)
    result = label_bytes(data, path=synth.path, sha256="", config=config)
    entry, table = result.entry, result.table.to_pydict()
    tol_ns = round(tolerance_ms * MS)
    pairs = expected_pairs(synth, tol_ns)
    times = table["log_time_ns"]
    assert len(set(times)) == len(times)  # no tactile frame twice
    assert times == [synth.tactile_ns[i] for i, _ in pairs]
    assert table["image_time_ns"] == [synth.camera_ns[j] for _, j in pairs]
    assert entry.n_unpaired == len(stable_frames(synth)) - len(pairs)
    assert entry.n_pairs + entry.n_unpaired + entry.n_filtered == len(synth.tactile_ns)


# -- repeatability and incremental runs ------------------------------------------------------------


def test_rerun_is_byte_identical_and_skips(
    logs: tuple[Path, dict[str, Synth]], dataset: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    raw, synths = logs
    before = snapshot(dataset)
    capsys.readouterr()
    assert main([str(raw), "--out", str(dataset)]) == 0
    out = capsys.readouterr().out
    assert f"0 labeled, {len(synths)} unchanged" in out
    assert snapshot(dataset) == before


@pytest.mark.slow
def test_parallel_run_matches_serial(logs: tuple[Path, dict[str, Synth]], dataset: Path) -> None:
    raw, _ = logs
    other = dataset.parent / "parallel"
    assert main([str(raw), "--out", str(other), "--jobs", "2", "-q"]) == 0
    assert snapshot(other) == snapshot(dataset)


def test_changed_config_relabels_and_changed_inputs_prune(
    logs: tuple[Path, dict[str, Synth]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    raw, synths = logs
    out = tmp_path / "ds"
    assert main([str(raw), "--out", str(out), "-q"]) == 0
    capsys.readouterr()
    assert main([str(raw), "--out", str(out), "-q", "--tolerance-ms", "20"]) == 0
    assert f"{len(synths)} labeled, 0 unchanged" in capsys.readouterr().out
    strict = read_manifest(out)
    assert strict.tolerance_ms == 20.0
    for entry in strict.trials:
        assert entry.n_pairs == len(expected_pairs(synths[entry.trial_id], 20 * MS))
    # Fewer inputs keep the other trials; --prune removes them.
    assert main([str(raw / "hw"), "--out", str(out), "--tolerance-ms", "20"]) == 0
    assert "0 labeled, 2 unchanged, 3 kept whose logs" in capsys.readouterr().out
    assert len(read_manifest(out).trials) == len(synths)
    assert main([str(raw / "hw"), "--out", str(out), "--tolerance-ms", "20", "--prune"]) == 0
    captured = capsys.readouterr().out
    assert "0 labeled, 2 unchanged, 3 removed by --prune)" in captured
    assert sorted(p.name for p in (out / "trials").iterdir() if not p.name.startswith(".")) == [
        "hw_fill.parquet",
        "hw_static.parquet",
    ]
    assert [e.trial_id for e in read_manifest(out).trials] == ["hw_fill", "hw_static"]


def test_exclude_mode_drops_slip_pairs(
    logs: tuple[Path, dict[str, Synth]], dataset: Path, tmp_path: Path
) -> None:
    raw, _ = logs
    out = tmp_path / "ds"
    assert main([str(raw / "sim"), "--out", str(out), "-q", "--events", "exclude"]) == 0
    marked = {e.trial_id: e for e in read_manifest(dataset).trials}
    for entry in read_manifest(out).trials:
        table = pq.read_table(out / entry.file).to_pydict()
        assert set(table["flags"]) <= {""}
        slip = marked[entry.trial_id].counts["slip"]
        assert slip > 0 and entry.counts["excluded_events"] == slip
        assert entry.n_pairs == marked[entry.trial_id].n_pairs - slip
        assert entry.n_pairs + entry.n_unpaired + entry.n_filtered == entry.n_tactile
