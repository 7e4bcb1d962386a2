"""A vt-liquid dataset written as a LeRobot dataset, format v3.0.

One trial is one episode, one pair one frame. The layout is LeRobot's (``lerobot.datasets``:
``utils.py`` paths, ``dataset_metadata.py`` episodes, ``compute_stats.py`` statistics)::

    OUT/
      meta/info.json                          codebase_version v3.0, fps, features, templates
      meta/stats.json                         per feature: min max mean std count q01..q99
      meta/tasks.parquet                      task (the pandas index), task_index
      meta/episodes/chunk-000/file-000.parquet one row per episode
      data/chunk-000/file-000.parquet         the frames of many episodes
      README.md                               the dataset card

Images are an ``image`` feature: a ``{bytes, path}`` struct column holding the dataset's
re-encoded JPEGs as they are (no second encoding), which is how LeRobot stores image features
in Parquet. A dataset with rows without an image (trials recorded without a camera,
:attr:`Manifest.has_images` false) is exported without the image feature. The commands in
force at each pair (dataset 1.4) are the ``action`` feature (:data:`ACTION_NAMES`); an older
dataset is exported without it. A data file holds whole episodes and is closed after about
:data:`DATA_FILE_SIZE_MB` of images; at :data:`CHUNKS_SIZE` files the next chunk begins.

LeRobot reads an episode as frames on a regular grid: ``delta_timestamps`` become frame
offsets (``round(dt * fps)``, ``get_delta_indices``) and are never checked against the
``timestamp`` column. So a trial whose pairs leave a gap in time (a pair the labeler dropped:
unpaired, a damaged frame, an excluded event) is split there into episodes (:data:`GAP_S`):
within an episode frame ``k + d`` is ``d / fps`` after frame ``k``, and a query that would
cross the gap is padded at the episode's edge (``_is_pad``) rather than landing on a frame
0.1 s away from the one asked for. ``trial_id`` and ``trial_segment`` in the episodes' metadata
name the trial and the part.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from labeling.card import CARD_NAME, TrialSummary, card_text, summarize
from labeling.contract import (
    COMMAND_COLUMNS,
    OPTIONAL_COLUMNS,
    Manifest,
    has_commands,
    read_manifest,
    trial_files,
)
from labeling.lerobot_stats import feature_stats, finite_stats, image_pixels
from schemas.errors import ConfigError, OutputExistsError
from schemas.tactile import CHANNEL_NAMES, N_CHANNELS

CODEBASE_VERSION: Final = "v3.0"
FPS: Final = 10
"""The pairs' rate: one pair per tactile frame (10 Hz)."""
CHUNKS_SIZE: Final = 1000
DATA_FILE_SIZE_MB: Final = 100
VIDEO_FILE_SIZE_MB: Final = 200
CHUNK_FILE: Final = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH: Final = "data/" + CHUNK_FILE + ".parquet"
EPISODES_PATH: Final = "meta/episodes/" + CHUNK_FILE + ".parquet"
IMAGE_KEY: Final = "observation.images.camera"
ACTION_KEY: Final = "action"
ACTION_NAMES: Final = COMMAND_COLUMNS
"""The ``action`` vector: the pump on (1.0) or off (0.0), its commanded flow (ml/s), the
gripper's commanded force (N; NaN before the first command), from the dataset's columns of the
same names."""
GAP_S: Final = 1.5 / FPS
"""Consecutive pairs further apart than this (1.5 frame periods) start a new episode."""
TASKS: Final = {
    "static": "hold the cup still while the liquid in it settles",
    "fill": "hold the cup while it is filled",
}

IMAGE_TYPE: Final = pa.struct([pa.field("bytes", pa.binary()), pa.field("path", pa.string())])


def features(manifest: Manifest, *, actions: bool = True) -> dict[str, dict[str, Any]]:
    """The ``features`` of ``info.json``: dtype, shape and names per column of the data files
    (no image feature where rows have no image; ``action`` where ``actions``)."""
    height, width = manifest.image_size
    one = (1,)
    feats: dict[str, dict[str, Any]] = {
        "observation.state": {
            "dtype": "float32",
            "shape": (N_CHANNELS,),
            "names": list(CHANNEL_NAMES),
        },
        "observation.tactile_baseline": {
            "dtype": "float32",
            "shape": (N_CHANNELS,),
            "names": list(CHANNEL_NAMES),
        },
        "observation.grip_force": {"dtype": "float32", "shape": one, "names": ["grip_force_n"]},
        ACTION_KEY: {
            "dtype": "float32",
            "shape": (len(ACTION_NAMES),),
            "names": list(ACTION_NAMES),
        },
        IMAGE_KEY: {
            "dtype": "image",
            "shape": (height, width, 3),
            "names": ["height", "width", "channels"],
        },
        "volume_ml": {"dtype": "float32", "shape": one, "names": ["volume_ml"]},
        "label": {"dtype": "int64", "shape": one, "names": ["label"]},
        "phase": {"dtype": "string", "shape": one, "names": None},
        "flags": {"dtype": "string", "shape": one, "names": None},
        "log_time_ns": {"dtype": "int64", "shape": one, "names": None},
        "timestamp": {"dtype": "float32", "shape": one, "names": None},
        "frame_index": {"dtype": "int64", "shape": one, "names": None},
        "episode_index": {"dtype": "int64", "shape": one, "names": None},
        "index": {"dtype": "int64", "shape": one, "names": None},
        "task_index": {"dtype": "int64", "shape": one, "names": None},
    }
    if not manifest.has_images:
        del feats[IMAGE_KEY]
    if not actions:
        del feats[ACTION_KEY]
    return feats


def _arrow_type(ft: dict[str, Any]) -> pa.DataType:
    if ft["dtype"] == "image":
        return IMAGE_TYPE
    value = pa.string() if ft["dtype"] == "string" else pa.from_numpy_dtype(np.dtype(ft["dtype"]))
    return value if tuple(ft["shape"]) == (1,) else pa.list_(value, ft["shape"][0])


def _hf_type(ft: dict[str, Any]) -> dict[str, Any]:
    """The feature as Hugging Face ``datasets`` describes it in a Parquet file's metadata."""
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": ft["dtype"], "_type": "Value"}
    if tuple(ft["shape"]) == (1,):
        return value
    return {"feature": value, "length": ft["shape"][0], "_type": "Sequence"}


def data_schema(feats: dict[str, dict[str, Any]]) -> pa.Schema:
    hf = {"info": {"features": {k: _hf_type(ft) for k, ft in feats.items()}}}
    return pa.schema(
        [pa.field(k, _arrow_type(ft)) for k, ft in feats.items()],
        metadata={"huggingface": json.dumps(hf)},
    )


# -- one trial as episodes -----------------------------------------------------------------------


@dataclass(slots=True)
class _Episode:
    table: pa.Table
    """The data rows, :func:`data_schema`."""
    numbers: dict[str, np.ndarray]
    """Per feature with statistics: (n, d) values; the image key: (n, 3, s, s) pixels."""
    image_bytes: int
    segment: int
    """Its part of the trial: 0, 1, ... (a trial split at gaps in time, :data:`GAP_S`)."""


def _column(table: pa.Table, name: str, width: int) -> np.ndarray:
    if name not in table.column_names and name in OPTIONAL_COLUMNS:
        return np.full((table.num_rows, width), np.nan, np.float32)
    values = table.column(name).combine_chunks()
    if width == 1:
        return values.to_numpy(zero_copy_only=False).reshape(-1, 1)
    return values.flatten().to_numpy(zero_copy_only=False).reshape(-1, width)


def segments(log_time_ns: np.ndarray, *, gap_s: float = GAP_S) -> list[slice]:
    """The runs of consecutive pairs no more than ``gap_s`` apart (log times in ns,
    ascending): one slice per episode, covering every pair in order."""
    t = np.asarray(log_time_ns, dtype=np.int64)
    if len(t) == 0:
        return []
    cuts = (np.flatnonzero(np.diff(t) > round(gap_s * 1e9)) + 1).tolist()
    bounds = [0, *cuts, len(t)]
    return [slice(a, b) for a, b in itertools.pairwise(bounds)]


def _trial_episodes(
    table: pa.Table,
    *,
    first_episode: int,
    first_index: int,
    task_index: int,
    schema: pa.Schema,
) -> list[_Episode]:
    """A trial's rows as episodes, split at gaps in time (:func:`segments`)."""
    t_ns = _column(table, "log_time_ns", 1).astype(np.int64).ravel()
    out = []
    for k, part in enumerate(segments(t_ns)):
        rows = table.slice(part.start, part.stop - part.start)
        ep = _episode(
            rows,
            episode_index=first_episode + k,
            first_index=first_index,
            task_index=task_index,
            schema=schema,
        )
        ep.segment = k
        first_index += rows.num_rows
        out.append(ep)
    return out


def _episode(
    table: pa.Table,
    *,
    episode_index: int,
    first_index: int,
    task_index: int,
    schema: pa.Schema,
) -> _Episode:
    n = table.num_rows
    t_ns = _column(table, "log_time_ns", 1).astype(np.int64).ravel()
    jpegs = table.column("image_jpeg").to_pylist()
    state = _column(table, "tactile_ut", N_CHANNELS).astype(np.float32)
    baseline = _column(table, "tactile_baseline_ut", N_CHANNELS).astype(np.float32)
    grip = _column(table, "grip_force_n", 1).astype(np.float32)
    volume = _column(table, "volume_ml", 1).astype(np.float32)
    label = _column(table, "label", 1).astype(np.int64)
    frame_index = np.arange(n, dtype=np.int64)
    actions = ACTION_KEY in schema.names
    action = (
        np.hstack([_column(table, c, 1).astype(np.float32) for c in ACTION_NAMES])
        if actions
        else np.zeros((n, 0), np.float32)
    )
    columns: dict[str, Any] = {
        "observation.state": state.tolist(),
        "observation.tactile_baseline": baseline.tolist(),
        "observation.grip_force": grip.ravel(),
        ACTION_KEY: action.tolist(),
        IMAGE_KEY: [
            {"bytes": b, "path": f"episode-{episode_index:06d}/frame-{i:06d}.jpg"}
            for i, b in enumerate(jpegs)
        ],
        "volume_ml": volume.ravel(),
        "label": label.ravel(),
        "phase": table.column("phase"),
        "flags": table.column("flags"),
        "log_time_ns": t_ns,
        # seconds since the episode's first pair: the true times (no gap within an episode)
        "timestamp": ((t_ns - t_ns[0]) / 1e9).astype(np.float32) if n else t_ns.astype(np.float32),
        "frame_index": frame_index,
        "episode_index": np.full(n, episode_index, np.int64),
        "index": first_index + frame_index,
        "task_index": np.full(n, task_index, np.int64),
    }
    arrays = [pa.array(columns[f.name], type=f.type) for f in schema]
    rows = pa.Table.from_arrays(arrays, schema=schema)
    images = IMAGE_KEY in schema.names
    numbers = {
        "observation.state": state,
        "observation.tactile_baseline": baseline,
        "observation.grip_force": grip,
        **({ACTION_KEY: action} if actions else {}),
        **({IMAGE_KEY: image_pixels(jpegs)} if images else {}),
        "volume_ml": volume,
        "label": label,
        "log_time_ns": t_ns.reshape(-1, 1),
        "timestamp": np.asarray(columns["timestamp"]).reshape(-1, 1),
        "frame_index": frame_index.reshape(-1, 1),
        "episode_index": np.asarray(columns["episode_index"]).reshape(-1, 1),
        "index": np.asarray(columns["index"]).reshape(-1, 1),
        "task_index": np.asarray(columns["task_index"]).reshape(-1, 1),
    }
    return _Episode(rows, numbers, sum(len(b or b"") for b in jpegs), 0)


# -- the export ----------------------------------------------------------------------------------


@dataclass(slots=True)
class LerobotReport:
    """What an export wrote (for the command's output)."""

    out: Path
    episodes: int = 0
    frames: int = 0
    data_files: int = 0
    tasks: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    """Trials left out: a LeRobot episode has at least one frame."""
    trials: int = 0
    """Trials exported (each one episode or more)."""
    split_trials: list[str] = field(default_factory=list)
    """Trials split into several episodes at gaps in time (:data:`GAP_S`)."""
    actions: bool = True
    """The export has the ``action`` feature (False: a dataset before 1.4)."""
    no_stats: list[str] = field(default_factory=list)
    """Features left out of ``meta/stats.json``: some dimension has no finite value."""


def _temp_dir(out: Path) -> Path:
    return out.parent / f".{out.name}.tmp-{os.getpid()}"


def check_output(out: Path) -> None:
    """Refuse an ``--out`` that exists (an export never overwrites) or whose parent is missing."""
    if out.exists() or out.is_symlink():
        raise OutputExistsError(out, "give a folder that does not exist yet")
    if not out.parent.is_dir():
        raise ConfigError(f"--out {out}: its parent folder {out.parent} does not exist")


def export_lerobot(dataset: Path, out: Path, *, robot_type: str | None = None) -> LerobotReport:
    """Write the vt-liquid dataset at ``dataset`` as a LeRobot v3.0 dataset at ``out``.

    ``out`` must not exist: the export is written into a hidden folder beside it and renamed
    into place when complete, so ``out`` is either absent or a whole dataset. Raises
    :class:`DatasetError` for an unreadable dataset, :class:`OutputExistsError` /
    :class:`ConfigError` for an unusable ``out``.
    """
    dataset, out = Path(dataset), Path(out)
    manifest = read_manifest(dataset)
    paths = trial_files(dataset, manifest)
    check_output(out)
    temp = _temp_dir(out)
    shutil.rmtree(temp, ignore_errors=True)
    try:
        report = _write(dataset, temp, manifest, paths, robot_type=robot_type)
        os.rename(temp, out)
    except BaseException:
        shutil.rmtree(temp, ignore_errors=True)
        raise
    report.out = out
    return report


def _write(
    dataset: Path,
    root: Path,
    manifest: Manifest,
    paths: list[Path],
    *,
    robot_type: str | None,
) -> LerobotReport:
    actions = has_commands(paths)
    feats = features(manifest, actions=actions)
    schema = data_schema(feats)
    report = LerobotReport(out=root, actions=actions)
    tasks: dict[str, int] = {}
    episodes: list[dict[str, Any]] = []
    all_numbers: dict[str, list[np.ndarray]] = {}
    summaries: list[TrialSummary] = []
    files = _DataFiles(root, schema)
    try:
        for entry, path in zip(manifest.trials, paths, strict=True):
            if entry.n_pairs == 0:
                report.skipped.append(f"{entry.trial_id}: no pairs")
                continue
            table = pq.read_table(path)
            if table.num_rows == 0:
                report.skipped.append(f"{entry.trial_id}: no pairs")
                continue
            task = TASKS.get(entry.scenario, f"hold the cup ({entry.scenario})")
            parts = _trial_episodes(
                table,
                first_episode=len(episodes),
                first_index=report.frames,
                task_index=tasks.setdefault(task, len(tasks)),
                schema=schema,
            )
            for ep in parts:
                chunk, file = files.add(ep)
                n = ep.table.num_rows
                row: dict[str, Any] = {
                    "episode_index": len(episodes),
                    "tasks": [task],
                    "length": n,
                    "data/chunk_index": chunk,
                    "data/file_index": file,
                    "dataset_from_index": report.frames,
                    "dataset_to_index": report.frames + n,
                    "meta/episodes/chunk_index": 0,
                    "meta/episodes/file_index": 0,
                    "trial_id": entry.trial_id,
                    "trial_segment": ep.segment,
                }
                for key, values in ep.numbers.items():
                    all_numbers.setdefault(key, []).append(values)
                    for stat, value in feature_stats(values).items():
                        row[f"stats/{key}/{stat}"] = value
                episodes.append(row)
                report.frames += n
            report.trials += 1
            if len(parts) > 1:
                report.split_trials.append(entry.trial_id)
            volume = _column(table, "volume_ml", 1).astype(np.float32).ravel().tolist()
            labels = table.column("label").to_pylist()
            summaries.append(summarize(entry.trial_id, volume, labels, manifest))
    finally:
        files.close()
    report.episodes = len(episodes)
    report.data_files = files.count
    report.tasks = list(tasks)
    meta = root / "meta"
    _write_episodes(root / EPISODES_PATH.format(chunk_index=0, file_index=0), episodes)
    _write_tasks(meta / "tasks.parquet", tasks)
    stats = {k: feature_stats(np.concatenate(v)) for k, v in all_numbers.items()}
    report.no_stats = [k for k, v in stats.items() if not finite_stats(v)]
    _write_json(meta / "stats.json", {k: v for k, v in stats.items() if k not in report.no_stats})
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type or _robot_type(manifest),
        "total_episodes": report.episodes,
        "total_frames": report.frames,
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_SIZE_MB,
        "video_files_size_in_mb": VIDEO_FILE_SIZE_MB,
        "fps": FPS,
        "splits": {"train": f"0:{report.episodes}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": {k: {**ft, "shape": list(ft["shape"])} for k, ft in feats.items()},
    }
    _write_json(meta / "info.json", info)
    (root / CARD_NAME).write_text(_card(manifest, summaries, report, dataset), encoding="utf-8")
    return report


def _robot_type(manifest: Manifest) -> str:
    rigs = sorted({e.rig for e in manifest.trials if e.rig})
    return "vt_liquid_" + ("_".join(rigs) if rigs else "gripper")


class _DataFiles:
    """The data Parquet files: whole episodes appended until a file holds about
    :data:`DATA_FILE_SIZE_MB` of images, then the next file (the next chunk after
    :data:`CHUNKS_SIZE` files)."""

    def __init__(self, root: Path, schema: pa.Schema) -> None:
        self.root, self.schema = root, schema
        self.chunk, self.file, self.count = 0, 0, 0
        self._writer: pq.ParquetWriter | None = None
        self._bytes = 0

    def add(self, ep: _Episode) -> tuple[int, int]:
        if self._writer is not None and self._bytes + ep.image_bytes > DATA_FILE_SIZE_MB * 2**20:
            self._writer.close()
            self._writer, self._bytes = None, 0
            self.file += 1
            if self.file == CHUNKS_SIZE:
                self.chunk, self.file = self.chunk + 1, 0
        if self._writer is None:
            path = self.root / DATA_PATH.format(chunk_index=self.chunk, file_index=self.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = pq.ParquetWriter(path, self.schema)
            self.count += 1
        self._writer.write_table(ep.table)
        self._bytes += ep.image_bytes
        return self.chunk, self.file

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def _write_episodes(path: Path, episodes: list[dict[str, Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    keys: list[str] = list(episodes[0]) if episodes else ["episode_index", "tasks", "length"]
    columns: dict[str, list[Any]] = {k: [row.get(k) for row in episodes] for k in keys}
    table = pa.table(columns) if episodes else pa.table({k: pa.array([], pa.int64()) for k in keys})
    pq.write_table(table, path)


def _write_tasks(path: Path, tasks: dict[str, int]) -> None:
    """``tasks.parquet`` as pandas writes LeRobot's task frame: ``task`` is the index."""
    names = list(tasks)
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    schema = pa.schema(
        [pa.field("task_index", pa.int64()), pa.field("task", pa.string())],
        metadata={"pandas": json.dumps(pandas_meta)},
    )
    table = pa.table({"task_index": [tasks[t] for t in names], "task": names}, schema=schema)
    pq.write_table(table, path)


def _write_json(path: Path, value: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value, indent=4, allow_nan=False) + "\n", encoding="utf-8")


def _card(
    manifest: Manifest, summaries: list[TrialSummary], report: LerobotReport, dataset: Path
) -> str:
    split = (
        f", {len(report.split_trials)} of them split at gaps in time into several episodes"
        if report.split_trials
        else ""
    )
    layout = (
        f"This is a [LeRobot](https://github.com/huggingface/lerobot) dataset, format "
        f"{CODEBASE_VERSION}, exported by vt-export from the vt-liquid dataset `{dataset.name}`: "
        f"{report.episodes} episodes from {report.trials} trials{split}, {report.frames} frames "
        f"at {FPS} fps (one per image/tactile pair; `timestamp` is the true time since the "
        "episode's first pair, and a trial is split where consecutive pairs lie more than "
        f"{GAP_S:g} s apart, so that frame k + d is d / {FPS} s after frame k; the episodes' "
        "`trial_id` and `trial_segment` name the trial and the part). "
        "`observation.state` is the 27 tactile values (microtesla), "
        "`observation.tactile_baseline` the trial's pre-contact baseline (subtract it to tare), "
        "`observation.grip_force` the gripper's measured force (N)"
        + (
            ", `observation.images.camera` the camera frame"
            if manifest.has_images
            else ", and no camera frame (recorded without a camera)"
        )
        + "; `volume_ml` and `label` are the targets. "
        + (
            "`action` is the commands in force at each frame: `pump_on` (1 on, 0 off), "
            "`pump_flow_ml_s` (the pump's commanded flow, delivered while it is on) and "
            "`grip_command_force_n` (the gripper's commanded force, N)."
            if report.actions
            else "There is no `action`: the dataset (before version 1.4) holds no pump or "
            "grip commands; relabel its logs with vt-label to add them."
        )
        + (f" Left out: {'; '.join(report.skipped)}." if report.skipped else "")
        + (
            f" Without statistics (no finite value): {', '.join(report.no_stats)}."
            if report.no_stats
            else ""
        )
    )
    front = [
        "task_categories:",
        "- robotics",
        "tags:",
        "- LeRobot",
        "- tactile",
        "- vt-liquid",
        "configs:",
        "- config_name: default",
        "  data_files: data/*/*.parquet",
    ]
    return card_text(
        manifest,
        summaries,
        title="vt-liquid visuo-tactile dataset (LeRobot)",
        layout=layout,
        front_matter=front,
    )


def iter_data_files(root: Path) -> Iterator[Path]:
    """The data Parquet files of a LeRobot dataset at ``root``, in chunk and file order."""
    yield from sorted((root / "data").glob("chunk-*/file-*.parquet"))
