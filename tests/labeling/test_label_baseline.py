"""vt-label: the skin's pre-contact baseline on every pair, and duplicated tactile messages."""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labeling.cli import main
from labeling.config import LabelConfig
from labeling.contract import DATASET_VERSION, read_manifest, trial_files
from labeling.store import FOOTER_KEY
from labeling.trial import label_bytes, unique_tactile
from schemas.tactile import MIN_BASELINE_FRAMES
from tests.support.datasets import manifest_as_1_0
from tests.support.labels import Synth, write_trial, write_trials

S = 1_000_000_000


def _table(dataset: Path, trial_id: str) -> dict[str, list]:
    entry = next(e for e in read_manifest(dataset).trials if e.trial_id == trial_id)
    return pq.read_table(dataset / entry.file).to_pydict()


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Synth]]:
    raw = tmp_path_factory.mktemp("raw")
    synths = write_trials(raw, 3, hold_s=1.5, image_size=(48, 36))
    # an old log: no approach phase, so no pre-contact frames
    synths.append(
        write_trial(
            raw / "old.mcap", trial_id="old", approach_s=None, hold_s=1.5, image_size=(48, 36)
        )
    )
    # a short approach: fewer frames than the protocol guarantees
    synths.append(
        write_trial(
            raw / "short.mcap", trial_id="short", approach_s=0.25, hold_s=1.5, image_size=(48, 36)
        )
    )
    return raw, {s.trial_id: s for s in synths}


@pytest.fixture(scope="module")
def dataset(logs: tuple[Path, dict[str, Synth]], tmp_path_factory: pytest.TempPathFactory) -> Path:
    raw, _ = logs
    out = tmp_path_factory.mktemp("ds") / "dataset"
    assert main([str(raw), "--out", str(out), "-q"]) == 0  # notes, not problems
    return out


def test_every_pair_carries_its_trials_pre_contact_baseline(
    logs: tuple[Path, dict[str, Synth]], dataset: Path
) -> None:
    _, synths = logs
    manifest = read_manifest(dataset)
    assert manifest.dataset_version == DATASET_VERSION == "1.4"
    for entry in manifest.trials:
        synth = synths[entry.trial_id]
        table = _table(dataset, entry.trial_id)
        baseline = np.array(table["tactile_baseline_ut"], dtype=np.float32)
        assert baseline.shape == (entry.n_pairs, 27) and entry.n_pairs > 0
        want = synth.baseline()
        n_frames = entry.counts["baseline_frames"]
        if entry.trial_id == "old":
            assert n_frames == 0 and np.isnan(baseline).all() and np.isnan(want).all()
            assert entry.counts["no_baseline"] == entry.n_pairs
            assert "no pre-contact baseline" in entry.note
            continue
        # the median of the approach frames, the same on every row of the trial
        assert np.array_equal(baseline, np.broadcast_to(want, baseline.shape))
        assert entry.counts["no_baseline"] == 0
        assert n_frames == (3 if entry.trial_id == "short" else 6)
        assert (n_frames < MIN_BASELINE_FRAMES) == ("baseline from 3 approach frames" in entry.note)
    assert manifest.counts["baseline_frames"] == 3 * 6 + 3
    assert manifest.counts["no_baseline"] == next(
        e.n_pairs for e in manifest.trials if e.trial_id == "old"
    )


def test_manifest_holds_the_tared_inputs_statistics(dataset: Path) -> None:
    manifest = read_manifest(dataset)
    tared, raw = [], []
    for path in trial_files(dataset, manifest):
        table = pq.read_table(path)
        values = np.array(table.column("tactile_ut").to_pylist(), dtype=np.float32)
        baseline = np.array(table.column("tactile_baseline_ut").to_pylist(), dtype=np.float32)
        raw.append(values)
        if np.isfinite(baseline).all():
            tared.append(values - baseline)
    x = np.concatenate(tared).astype(np.float64)
    assert len(x) == manifest.n_pairs - manifest.counts["no_baseline"] > 0
    assert np.allclose(manifest.tactile_tared_mean, x.mean(axis=0), rtol=1e-9, atol=1e-9)
    assert np.allclose(manifest.tactile_tared_std, x.std(axis=0), rtol=1e-9)
    # the raw statistics still cover every pair
    assert np.allclose(
        manifest.tactile_mean, np.concatenate(raw).astype(np.float64).mean(0), rtol=1e-12
    )
    # taring removes the skin's offset: the tared mean is far smaller than the raw one
    assert np.abs(manifest.tactile_tared_mean).mean() < 0.2 * np.abs(manifest.tactile_mean).mean()


def test_a_log_without_approach_frames_is_a_note_not_a_problem(
    logs: tuple[Path, dict[str, Synth]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, synths = logs
    out = tmp_path / "ds"
    assert main([str(synths["old"].path), "--out", str(out), "-q"]) == 0
    err = capsys.readouterr().err
    assert "note:" in err and "no pre-contact baseline" in err and err.count("\n") == 1
    manifest = read_manifest(out)
    assert manifest.tactile_tared_mean == [] and manifest.tactile_tared_std == []


def test_config_digest_covers_the_new_settings_and_version() -> None:
    base = LabelConfig()
    assert LabelConfig(image_roi="none").output_key() != base.output_key()
    # the digest the 1.0 labeler wrote for the default settings: existing datasets relabel
    assert base.output_key() != "64fa3a2f08c90d1e"


# -- duplicated tactile messages ---------------------------------------------------------------


@settings(max_examples=15, deadline=None)
@given(dups=st.dictionaries(st.integers(0, 33), st.sampled_from(["time", "sequence"]), max_size=12))
def test_duplicated_tactile_messages_are_counted_noted_and_paired_once(
    dups: dict[int, str],
) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        synth = write_trial(
            Path(tmp) / "t.mcap", hold_s=1.5, image_size=(32, 24), duplicate_tactile=dups
        )
        data = synth.path.read_bytes()
    result = label_bytes(data, path=synth.path, sha256="", config=LabelConfig())
    entry, table = result.entry, result.table.to_pydict()
    assert synth.duplicates == len(dups)
    assert entry.counts["duplicate_tactile"] == len(dups)
    assert entry.n_tactile == len(synth.tactile_ns) + len(dups)
    assert entry.n_pairs + entry.n_unpaired + entry.n_filtered == entry.n_tactile
    times = table["log_time_ns"]
    assert len(set(times)) == len(times)  # each frame paired once
    # the pairs are those of the same log written without the duplicates
    with tempfile.TemporaryDirectory() as tmp:
        clean = write_trial(Path(tmp) / "c.mcap", hold_s=1.5, image_size=(32, 24))
        plain = label_bytes(
            clean.path.read_bytes(), path=clean.path, sha256="", config=LabelConfig()
        )
    assert times == plain.table.column("log_time_ns").to_pylist()
    assert table["tactile_ut"] == plain.table.column("tactile_ut").to_pylist()
    assert table["tactile_baseline_ut"] == plain.table.column("tactile_baseline_ut").to_pylist()
    assert ("duplicated tactile message" in entry.note) == bool(dups)


@settings(max_examples=200, deadline=None)
@given(
    messages=st.lists(
        st.tuples(st.integers(0, 30), st.sampled_from(["a", "b"]), st.integers(0, 30)),
        max_size=40,
    )
)
def test_unique_tactile_keeps_the_first_copy_of_each_time_and_sequence(
    messages: list[tuple[int, str, int]],
) -> None:
    messages.sort(key=lambda m: m[0])  # log order
    keep = unique_tactile(messages)
    kept = [messages[i] for i in keep]
    assert keep == sorted(keep)
    assert len({t for t, _, _ in kept}) == len(kept)  # no log time twice
    numbered = {s for _, s, q in messages if q != 0}
    seqs = [(s, q) for _, s, q in kept if s in numbered]
    assert len(set(seqs)) == len(seqs)  # no sequence number of a sensor twice
    # a message is dropped only for an earlier copy's time or sequence number
    for i, (t, s, q) in enumerate(messages):
        if i not in keep:
            assert any(
                pt == t or (s in numbered and (ps, pq) == (s, q))
                for pt, ps, pq in (messages[j] for j in keep if j < i)
            )


def test_a_sensor_that_does_not_number_its_frames_is_compared_by_time_only() -> None:
    messages = [(t, "skin0", 0) for t in (10, 20, 20, 30)]
    assert unique_tactile(messages) == [0, 1, 3]


# -- datasets of the previous minor version -------------------------------------------------------


def _as_version_1_0(dataset: Path) -> None:
    """Rewrite a dataset as the 1.0 labeler left it: no baseline column, the old footer digest,
    a 1.0 manifest without the new fields."""
    for path in sorted((dataset / "trials").glob("*.parquet")):
        table = pq.read_table(path)
        meta = dict(table.schema.metadata)
        footer = json.loads(meta[FOOTER_KEY])
        footer["output_key"] = "64fa3a2f08c90d1e"
        footer.pop("tared_stats")
        footer["entry"].pop("image_roi_px")
        meta[FOOTER_KEY] = json.dumps(footer).encode()
        table = table.drop_columns(["tactile_baseline_ut"]).replace_schema_metadata(meta)
        pq.write_table(table, path)
    manifest_as_1_0(dataset)


def test_a_1_0_dataset_reads_and_is_relabeled_in_place(
    logs: tuple[Path, dict[str, Synth]],
    dataset: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    raw, synths = logs
    old = tmp_path / "old"
    shutil.copytree(dataset, old)
    _as_version_1_0(old)
    manifest = read_manifest(old)  # another minor of the same major reads
    assert manifest.dataset_version == "1.0" and manifest.image_roi_px is None
    assert manifest.tactile_tared_mean == [] and manifest.trials[0].image_roi_px is None
    capsys.readouterr()
    assert main([str(raw), "--out", str(old), "-q"]) == 0
    assert f"({len(synths)} labeled, 0 unchanged" in capsys.readouterr().out
    for path in trial_files(old, read_manifest(old)):
        assert "tactile_baseline_ut" in pq.read_schema(path).names
    assert read_manifest(old).dataset_version == DATASET_VERSION
    assert len(read_manifest(old).trials) == len(synths)


def test_a_newer_minor_versions_unknown_fields_are_ignored(dataset: Path, tmp_path: Path) -> None:
    raw = json.loads((dataset / "manifest.json").read_text())
    raw["dataset_version"] = "1.9"
    raw["something_new"] = {"a": 1}
    raw["trials"][0]["also_new"] = 3
    (tmp_path / "manifest.json").write_text(json.dumps(raw))
    manifest = read_manifest(tmp_path)
    assert manifest.n_pairs == read_manifest(dataset).n_pairs


def test_the_baseline_column_is_dictionary_encoded_and_compressed(dataset: Path) -> None:
    meta = pq.ParquetFile(next((dataset / "trials").glob("*.parquet"))).metadata
    names = [meta.schema.column(i).path for i in range(meta.num_columns)]
    column = meta.row_group(0).column(names.index("tactile_baseline_ut.list.element"))
    assert column.compression == "ZSTD" and "RLE_DICTIONARY" in column.encodings
    assert not column.is_stats_set
    # a trial's 27 values once, not once per row
    assert column.total_compressed_size < 4 * 27 * meta.row_group(0).num_rows / 4
