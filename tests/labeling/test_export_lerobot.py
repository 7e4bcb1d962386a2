"""vt-export --format lerobot: the LeRobot v3.0 layout, read back with pyarrow, polars and
Rerun's LeRobot loader; the dataset cards; the command's errors."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from labeling.card import CARD_NAME, write_card
from labeling.contract import read_manifest
from labeling.export_cli import main
from labeling.lerobot import ACTION_KEY, GAP_S, IMAGE_KEY, TASKS, segments
from schemas.tactile import CHANNEL_NAMES
from tests.support.training import write_dataset

N_TRIALS, PAIRS = 4, 5


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("vt")
    return write_dataset(
        root / "ds", n_trials=N_TRIALS, pairs_per_trial=PAIRS, without_baseline=frozenset({1})
    )


@pytest.fixture(scope="module")
def exported(source: Path) -> Path:
    out = source.parent / "lerobot"
    assert main([str(source), "--format", "lerobot", "--out", str(out), "-q"]) == 0
    return out


def _info(root: Path) -> dict:
    return json.loads((root / "meta" / "info.json").read_text())


def test_layout_and_info(exported: Path) -> None:
    info = _info(exported)
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10
    assert info["total_episodes"] == N_TRIALS and info["total_frames"] == N_TRIALS * PAIRS
    assert info["splits"] == {"train": f"0:{N_TRIALS}"} and info["total_tasks"] == 1
    assert info["video_path"] is None
    data = exported / info["data_path"].format(chunk_index=0, file_index=0)
    assert data == exported / "data" / "chunk-000" / "file-000.parquet"
    assert sorted(
        p.relative_to(exported).as_posix() for p in exported.rglob("*") if p.is_file()
    ) == [
        CARD_NAME,
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
    ]
    feats = info["features"]
    assert feats["observation.state"]["names"] == list(CHANNEL_NAMES)
    table = pq.read_table(data)
    assert table.num_rows == info["total_frames"]
    assert set(table.column_names) == set(feats)
    for name, ft in feats.items():
        column = table.column(name).combine_chunks()
        if ft["dtype"] == "image":
            assert ft["shape"] == [48, 48, 3]
            for cell in column.to_pylist():
                image = cv2.imdecode(np.frombuffer(cell["bytes"], np.uint8), cv2.IMREAD_COLOR)
                assert image.shape == tuple(ft["shape"]) and cell["path"].endswith(".jpg")
        elif ft["shape"] == [1]:
            assert not hasattr(column.type, "list_size") and len(column) == table.num_rows
        else:
            assert column.type.list_size == ft["shape"][0]
            assert column.type.value_type.to_pandas_dtype() == np.dtype(ft["dtype"])


def test_frames_and_episodes_agree(source: Path, exported: Path) -> None:
    df = pl.read_parquet(exported / "data" / "chunk-000" / "file-000.parquet")
    episodes = pl.read_parquet(exported / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    assert df["index"].to_list() == list(range(N_TRIALS * PAIRS))
    assert episodes["episode_index"].to_list() == list(range(N_TRIALS))
    manifest = read_manifest(source)
    assert episodes["trial_id"].to_list() == [e.trial_id for e in manifest.trials]
    for row in episodes.iter_rows(named=True):
        frames = df.filter(pl.col("episode_index") == row["episode_index"])
        assert len(frames) == row["length"] == PAIRS
        assert frames["index"].to_list() == list(
            range(row["dataset_from_index"], row["dataset_to_index"])
        )
        assert frames["frame_index"].to_list() == list(range(PAIRS))
        assert (row["data/chunk_index"], row["data/file_index"]) == (0, 0)
        assert row["tasks"] == [TASKS["static"]]
        assert frames["timestamp"].to_list() == pytest.approx([0.1 * i for i in range(PAIRS)])
        trial = pl.read_parquet(source / "trials" / f"{row['trial_id']}.parquet")
        assert np.array_equal(
            frames["observation.state"].to_numpy(), trial["tactile_ut"].to_numpy()
        )
        assert frames["volume_ml"].to_list() == pytest.approx(trial["volume_ml"].to_list())
        assert frames["label"].to_list() == trial["label"].to_list()
        assert [c["bytes"] for c in frames[IMAGE_KEY].to_list()] == trial["image_jpeg"].to_list()
        assert row["stats/volume_ml/count"] == [PAIRS]
    tasks = pq.read_table(exported / "meta" / "tasks.parquet")
    assert tasks.to_pydict() == {"task_index": [0], "task": [TASKS["static"]]}
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]


def test_stats(exported: Path) -> None:
    stats = json.loads((exported / "meta" / "stats.json").read_text())
    df = pl.read_parquet(exported / "data" / "chunk-000" / "file-000.parquet")
    state = df["observation.state"].to_numpy()
    assert stats["observation.state"]["mean"] == pytest.approx(state.mean(0).tolist(), rel=1e-5)
    assert stats["observation.state"]["count"] == [len(df)]
    assert set(stats["observation.state"]) == {
        "min",
        "max",
        "mean",
        "std",
        "count",
        "q01",
        "q10",
        "q50",
        "q90",
        "q99",
    }
    image = np.asarray(stats[IMAGE_KEY]["mean"])
    assert image.shape == (3, 1, 1) and ((image > 0) & (image < 1)).all()
    # trial 1 has no baseline (NaN): it is left out of the statistics, which stay finite
    baseline = stats["observation.tactile_baseline"]["mean"]
    assert all(isinstance(v, float) for v in baseline)
    assert "phase" not in stats


def test_rerun_lerobot_loader_reads_it(exported: Path, tmp_path: Path) -> None:
    rrd = tmp_path / "export.rrd"
    code = (
        "import sys, rerun as rr; rr.init('vt_export_check'); rr.save(sys.argv[2]); "
        "rr.log_file_from_path(sys.argv[1]); rr.disconnect()"
    )
    subprocess.run([sys.executable, "-c", code, str(exported), str(rrd)], check=True, timeout=120)
    printed = subprocess.run(
        [sys.executable, "-m", "rerun_cli", "rrd", "print", str(rrd)],
        check=True,
        capture_output=True,
        text=True,
        timeout=120,
    ).stdout
    images = re.findall(rf"with (\d+) rows .* - /{re.escape(IMAGE_KEY)} - .*EncodedImage", printed)
    assert [int(n) for n in images] == [PAIRS] * N_TRIALS
    assert len(re.findall(r"- /observation\.state - data columns: \[Scalars", printed)) == N_TRIALS


def test_cards(source: Path, exported: Path) -> None:
    card = (exported / CARD_NAME).read_text()
    assert card.startswith("---\n") and "- LeRobot" in card and "v3.0" in card
    assert "| trial-003 | static | complete | 5 | 150.0 | 14 |" in card
    assert "`action` is the commands in force" in card and "of them split" not in card
    write_card(source, read_manifest(source))
    own = (source / CARD_NAME).read_text()
    assert (
        "trials/<trial_id>.parquet" in own
        and "| trial-000 | static | complete | 5 | 0.0 | 0 |" in own
    )
    write_card(source, read_manifest(source))
    assert (source / CARD_NAME).read_text() == own  # deterministic


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        ("exists", "refusing to overwrite"),
        ("no-dataset", "no manifest.json"),
        ("no-parent", "does not exist"),
        ("format", "invalid choice"),
    ],
)
def test_bad_arguments_exit_2(
    source: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], setup: str, message: str
) -> None:
    out = tmp_path / "out"
    dataset, fmt = source, "lerobot"
    if setup == "exists":
        out.mkdir()
        (out / "keep.txt").write_text("x")
    elif setup == "no-dataset":
        dataset = tmp_path / "nothing"
        dataset.mkdir()
    elif setup == "no-parent":
        out = tmp_path / "missing" / "out"
    else:
        fmt = "rlds"
    try:
        code = main([str(dataset), "--format", fmt, "--out", str(out)])
    except SystemExit as exc:  # argparse's usage errors
        code = exc.code  # type: ignore[assignment]
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    if setup == "exists":
        assert [p.name for p in out.iterdir()] == ["keep.txt"]
    else:
        assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]


def test_hugging_face_datasets_reads_it_as_lerobot_does(exported: Path) -> None:
    """LeRobot reads the frames with ``datasets.Dataset.from_parquet`` and the features of
    info.json, the tasks with pandas (``task`` the index). Skipped where they are not installed
    (they are no dependency of this project)."""
    datasets = pytest.importorskip("datasets")
    pd = pytest.importorskip("pandas")
    info = _info(exported)
    hf = {}
    for key, ft in info["features"].items():
        if ft["dtype"] == "image":
            hf[key] = datasets.Image()
        elif ft["shape"] == [1]:
            hf[key] = datasets.Value(ft["dtype"])
        else:
            hf[key] = datasets.Sequence(length=ft["shape"][0], feature=datasets.Value(ft["dtype"]))
    paths = [str(p) for p in sorted((exported / "data").glob("*/*.parquet"))]
    frames = datasets.Dataset.from_parquet(paths, features=datasets.Features(hf))
    assert len(frames) == info["total_frames"]
    item = frames[PAIRS + 1]
    assert item[IMAGE_KEY].size == (48, 48) and item["episode_index"] == 1
    assert len(item["observation.state"]) == len(CHANNEL_NAMES)
    embedded = datasets.Dataset.from_parquet(paths)  # the features from the files' metadata
    assert isinstance(embedded.features[IMAGE_KEY], datasets.Image)
    tasks = pd.read_parquet(exported / "meta" / "tasks.parquet")
    assert tasks.iloc[0].name == TASKS["static"] and int(tasks.loc[TASKS["static"]].task_index) == 0


def test_fill_trials_get_their_task_and_empty_trials_are_left_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    source = write_dataset(tmp_path / "ds", n_trials=3, pairs_per_trial=PAIRS)
    manifest = read_manifest(source)
    fill, empty = manifest.trials[1], manifest.trials[2]
    table = pq.read_table(source / fill.file)
    column = table.schema.get_field_index("scenario")
    pq.write_table(
        table.set_column(column, "scenario", pa.array(["fill"] * PAIRS)), source / fill.file
    )
    pq.write_table(pq.read_table(source / empty.file).slice(0, 0), source / empty.file)
    fill.scenario, empty.n_pairs = "fill", 0
    (source / "manifest.json").write_text(manifest.to_json())
    out = tmp_path / "lerobot"
    assert main([str(source), "--format", "lerobot", "--out", str(out), "-q"]) == 1
    assert capsys.readouterr().err == f"vt-export: left out {empty.trial_id}: no pairs\n"
    info = _info(out)
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (2, 2 * PAIRS, 2)
    episodes = pl.read_parquet(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    assert episodes["tasks"].to_list() == [[TASKS["static"]], [TASKS["fill"]]]
    frames = pl.read_parquet(out / "data" / "chunk-000" / "file-000.parquet")
    assert frames["task_index"].to_list() == [0] * PAIRS + [1] * PAIRS
    tasks = pq.read_table(out / "meta" / "tasks.parquet").to_pydict()
    assert tasks == {"task_index": [0, 1], "task": [TASKS["static"], TASKS["fill"]]}


def test_the_one_format_is_the_default(
    source: Path, exported: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "lerobot"
    capsys.readouterr()
    assert main([str(source), "--out", str(out), "-v"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].endswith(f"-> {out} (LeRobot v3.0)")
    assert lines[1:] == [f"  task 0: {TASKS['static']}"]
    assert _info(out) == _info(exported)


def _no_nan_json(text: str) -> object:
    def refuse(name: str) -> None:
        raise ValueError(f"{name} in JSON")

    return json.loads(text, parse_constant=refuse)


def test_action_is_the_commands_in_force(source: Path, exported: Path) -> None:
    feats = _info(exported)["features"]
    assert feats[ACTION_KEY] == {
        "dtype": "float32",
        "shape": [3],
        "names": ["pump_on", "pump_flow_ml_s", "grip_command_force_n"],
    }
    frames = pl.read_parquet(exported / "data" / "chunk-000" / "file-000.parquet")
    trials = pl.read_parquet(source / "trials" / "*.parquet")
    want = np.column_stack(
        [
            trials["pump_on"].cast(pl.Float32),
            trials["pump_flow_ml_s"],
            trials["grip_command_force_n"],
        ]
    )
    assert np.array_equal(np.stack(frames[ACTION_KEY].to_list()), want)
    stats = json.loads((exported / "meta" / "stats.json").read_text())
    assert stats[ACTION_KEY]["max"] == [0.0, 0.0, 12.0] and stats[ACTION_KEY]["count"] == [20]


def test_a_dataset_before_1_4_exports_without_action(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    source = write_dataset(tmp_path / "ds", n_trials=2, pairs_per_trial=PAIRS)
    for path in (source / "trials").glob("*.parquet"):
        pq.write_table(
            pq.read_table(path).drop_columns(["pump_on", "pump_flow_ml_s", "grip_command_force_n"]),
            path,
        )
    out = tmp_path / "lerobot"
    assert main([str(source), "--out", str(out), "-q"]) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no action feature" in err and "1.4" in err
    assert ACTION_KEY not in _info(out)["features"]
    assert ACTION_KEY not in json.loads((out / "meta" / "stats.json").read_text())
    assert ACTION_KEY not in pq.read_schema(out / "data" / "chunk-000" / "file-000.parquet").names
    assert "There is no `action`" in (out / CARD_NAME).read_text()


def test_stats_json_holds_no_null_without_any_baseline(tmp_path: Path) -> None:
    """Regression: a feature with no finite value (no trial has a baseline) was a list of
    null in stats.json, which LeRobot's normaliser refuses; it is left out, and the episodes'
    columns hold NaN."""
    source = write_dataset(
        tmp_path / "ds", n_trials=2, pairs_per_trial=PAIRS, without_baseline=frozenset({0, 1})
    )
    out = tmp_path / "lerobot"
    assert main([str(source), "--out", str(out), "-q"]) == 0
    text = (out / "meta" / "stats.json").read_text()
    stats = _no_nan_json(text)
    assert "null" not in text and isinstance(stats, dict)
    assert "observation.tactile_baseline" not in stats and "observation.state" in stats
    episodes = pl.read_parquet(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    mean = episodes["stats/observation.tactile_baseline/mean"].to_list()
    assert all(np.isnan(v).all() for v in mean)
    assert (
        "Without statistics (no finite value): observation.tactile_baseline."
        in (out / CARD_NAME).read_text()
    )
    _no_nan_json((out / "meta" / "info.json").read_text())


def test_segments_split_at_gaps() -> None:
    ms = 1_000_000
    assert segments(np.array([], np.int64)) == []
    assert segments(np.array([0, 100, 200]) * ms) == [slice(0, 3)]
    assert segments(np.array([0, 100, 300, 400, 410, 700]) * ms) == [
        slice(0, 2),
        slice(2, 5),
        slice(5, 6),
    ]
    assert segments(np.array([0, 150]) * ms) == [slice(0, 2)]  # 1.5 periods: the same episode
    assert segments(np.array([0, 151]) * ms) == [slice(0, 1), slice(1, 2)]
    assert pytest.approx(0.15) == GAP_S


def test_a_gap_in_time_splits_the_episode(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A pair the labeler dropped leaves 0.2 s between two frames: LeRobot would read the next
    frame as 0.1 s later, so the trial becomes two episodes, each on a regular grid."""
    source = write_dataset(tmp_path / "ds", n_trials=2, pairs_per_trial=PAIRS)
    manifest = read_manifest(source)
    entry = manifest.trials[1]
    table = pq.read_table(source / entry.file)
    kept = pa.concat_tables([table.slice(0, 2), table.slice(3)])  # pair 2 dropped
    pq.write_table(kept, source / entry.file)
    entry.n_pairs, manifest.n_pairs = PAIRS - 1, manifest.n_pairs - 1
    (source / "manifest.json").write_text(manifest.to_json())
    out = tmp_path / "lerobot"
    assert main([str(source), "--out", str(out)]) == 0
    assert "3 episodes (2 trials, 1 split at gaps), 9 frames" in capsys.readouterr().out
    info = _info(out)
    assert (info["total_episodes"], info["total_frames"]) == (3, 2 * PAIRS - 1)
    episodes = pl.read_parquet(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    assert episodes["trial_id"].to_list() == ["trial-000", "trial-001", "trial-001"]
    assert episodes["trial_segment"].to_list() == [0, 0, 1]
    assert episodes["length"].to_list() == [PAIRS, 2, 2]
    assert episodes["dataset_from_index"].to_list() == [0, 5, 7]
    frames = pl.read_parquet(out / "data" / "chunk-000" / "file-000.parquet")
    for row in episodes.iter_rows(named=True):
        ep = frames.filter(pl.col("episode_index") == row["episode_index"])
        assert ep["frame_index"].to_list() == list(range(row["length"]))
        # frame k lies k / fps after the episode's first: offsets in frames are offsets in time
        assert ep["timestamp"].to_list() == pytest.approx([0.1 * k for k in range(row["length"])])
    assert frames["log_time_ns"].to_list()[5:] == kept.column("log_time_ns").to_pylist()
    assert "1 of them split at gaps in time" in (out / CARD_NAME).read_text()
