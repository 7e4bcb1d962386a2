"""One trial log -> its labeled pairs: alignment, filters, ground truth, labels, images, the
skin's pre-contact baseline.

Memory is bounded by one trial: the log's bytes, its decoded small messages, and the
re-encoded (256 x 256) images of the exported pairs; camera frames are decoded one at a time.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa

from labeling.align import UNPAIRED, pair_nearest
from labeling.config import LabelConfig
from labeling.contract import ARROW_SCHEMA, TRIALS_DIR, TrialEntry, volume_to_label
from labeling.filters import near_events
from labeling.groundtruth import GroundTruth, PumpTrace, Samples, ground_truth
from labeling.images import reencode_jpeg
from labeling.stats import ChannelStats
from schemas import topics as T
from schemas.errors import LogError
from schemas.events import FLAG_KINDS, PHASE, EventMark, phase_events, stable_mask, stable_window
from schemas.grip import grip_window_means
from schemas.log import RawMessage, TrialLog, read_log
from schemas.tactile import (
    BASELINE_PHASE,
    MIN_BASELINE_FRAMES,
    N_CHANNELS,
    baseline_frames,
    contact_time_ns,
    pre_contact_baseline,
)
from schemas.vt_liquid_pb2 import VolumeSample

_SAFE = re.compile(r"[^A-Za-z0-9._-]")


@dataclass(slots=True)
class LabelledTrial:
    """One trial's labeled pairs, its dataset-index entry and its tactile statistics."""

    table: pa.Table
    entry: TrialEntry
    stats: ChannelStats
    """Of ``tactile_ut`` over the rows."""
    tared_stats: ChannelStats
    """Of ``tactile_ut - tactile_baseline_ut`` over the rows (empty without a baseline)."""


@dataclass(slots=True)
class _Streams:
    """The topics of one log, reduced to arrays (log times in ns, ascending)."""

    tactile_ns: list[int] = field(default_factory=list)
    tactile: list[list[float]] = field(default_factory=list)
    bad_tactile: int = 0
    duplicate_tactile: int = 0
    """Tactile messages with the log time or the sensor sequence number of an earlier one."""
    sensor_ids: set[str] = field(default_factory=set)
    """The skins the tactile frames name (``TactileFrame.sensor_id``)."""
    camera: list[RawMessage] = field(default_factory=list)
    grip_ns: list[int] = field(default_factory=list)
    grip_force_n: list[float] = field(default_factory=list)
    events: list[EventMark] = field(default_factory=list)
    volume: dict[int, tuple[list[int], list[float]]] = field(default_factory=dict)
    pump_ns: list[int] = field(default_factory=list)
    pump_on: list[bool] = field(default_factory=list)
    pump_flow: list[float] = field(default_factory=list)
    grip_command_ns: list[int] = field(default_factory=list)
    grip_command_force_n: list[float] = field(default_factory=list)


def trial_file_name(trial_id: str) -> str:
    """The dataset-relative path of a trial's Parquet file (id made safe for file systems)."""
    safe = _SAFE.sub("_", trial_id).lstrip(".") or "trial"
    return f"{TRIALS_DIR}/{safe}.parquet"


def unique_tactile(messages: list[tuple[int, str, int]]) -> list[int]:
    """Indices of the tactile messages to keep, given ``(log_time_ns, sensor_id, sequence)`` of
    each in log order: a message with the log time of an earlier one, or the sequence number of
    an earlier one of its sensor, is a duplicate (a resent or twice-written frame) and only its
    first copy is kept. A sensor whose frames all carry sequence 0 does not number them (the
    protobuf default), so only their log times are compared.
    """
    numbered = {sensor for _, sensor, seq in messages if seq != 0}
    times: set[int] = set()
    sequences: set[tuple[str, int]] = set()
    keep = []
    for i, (time_ns, sensor, seq) in enumerate(messages):
        key = (sensor, seq)
        if time_ns in times or (sensor in numbered and key in sequences):
            continue
        times.add(time_ns)
        sequences.add(key)
        keep.append(i)
    return keep


def _read_streams(log: TrialLog) -> _Streams:
    s = _Streams()
    tactile: list[tuple[int, str, int, list[float]]] = []
    for raw in log.raw:
        topic = raw.topic
        if topic == T.CAMERA:
            s.camera.append(raw)  # decoded later, only if paired
        elif topic == T.TACTILE:
            frame = log.decode(raw)
            tactile.append((raw.log_time_ns, frame.sensor_id, frame.sequence, list(frame.flux_ut)))
        elif topic == T.GRIPPER_STATE:
            s.grip_ns.append(raw.log_time_ns)
            s.grip_force_n.append(log.decode(raw).force_n)
        elif topic == T.GRIPPER_COMMAND:
            s.grip_command_ns.append(raw.log_time_ns)
            s.grip_command_force_n.append(log.decode(raw).force_n)
        elif topic == T.EVENTS:
            s.events.append(EventMark.of(raw.log_time_ns, log.decode(raw)))
        elif topic == T.GROUND_TRUTH:
            sample = log.decode(raw)
            if math.isfinite(sample.volume_ml):  # a sensor glitch is no ground truth
                times, values = s.volume.setdefault(sample.source, ([], []))
                times.append(raw.log_time_ns)
                values.append(sample.volume_ml)
        elif topic == T.PUMP_STATE:
            state = log.decode(raw)
            s.pump_ns.append(raw.log_time_ns)
            s.pump_on.append(state.on)
            flow = state.commanded_flow_ml_s
            s.pump_flow.append(flow if math.isfinite(flow) else 0.0)
    s.sensor_ids = {sensor for _, sensor, _, _ in tactile}
    keep = unique_tactile([(t, sensor, seq) for t, sensor, seq, _ in tactile])
    s.duplicate_tactile = len(tactile) - len(keep)
    for i in keep:
        time_ns, _, _, flux = tactile[i]
        if len(flux) == N_CHANNELS and all(math.isfinite(v) for v in flux):
            s.tactile_ns.append(time_ns)
            s.tactile.append(flux)
        else:
            s.bad_tactile += 1
    return s


def _finite(value: float | None) -> float | None:
    return value if value is not None and math.isfinite(value) else None


def _samples(streams: _Streams, source: int) -> Samples:
    times, values = streams.volume.get(source, ([], []))
    return Samples(np.array(times, dtype=np.int64), np.array(values, dtype=np.float64))


def _commands(s: _Streams) -> tuple[pl.DataFrame, pl.DataFrame]:
    """The pump's states and the gripper's commanded forces by log time, sorted (a stable sort:
    of two at one log time, the later logged wins in the as-of join)."""
    pump = pl.DataFrame(
        {"log_time_ns": s.pump_ns, "pump_on": s.pump_on, "pump_flow_ml_s": s.pump_flow},
        schema={"log_time_ns": pl.Int64, "pump_on": pl.Boolean, "pump_flow_ml_s": pl.Float64},
    ).sort("log_time_ns", maintain_order=True)
    grip = pl.DataFrame(
        {"log_time_ns": s.grip_command_ns, "grip_command_force_n": s.grip_command_force_n},
        schema={"log_time_ns": pl.Int64, "grip_command_force_n": pl.Float64},
    ).sort("log_time_ns", maintain_order=True)
    return pump, grip


def _frame_table(s: _Streams, grip_window_s: float) -> pl.DataFrame:
    """Tactile frames with the phase and the commands in force at each (latest at or before;
    the pump off at 0 ml/s and no grip command before the first) and the grip force the models
    read (:func:`schemas.grip.grip_window_means` over ``grip_window_s``)."""
    frames = pl.DataFrame(
        {"log_time_ns": s.tactile_ns, "frame": range(len(s.tactile_ns))},
        schema={"log_time_ns": pl.Int64, "frame": pl.Int64},
    )
    phases = pl.DataFrame(
        {
            "log_time_ns": [e.log_time_ns for e in s.events if e.kind == PHASE],
            "phase": [e.phase for e in s.events if e.kind == PHASE],
        },
        schema={"log_time_ns": pl.Int64, "phase": pl.String},
    )
    grip = grip_window_means(
        np.asarray(s.grip_ns, dtype=np.int64),
        np.asarray(s.grip_force_n, dtype=np.float64),
        np.asarray(s.tactile_ns, dtype=np.int64),
        grip_window_s,
    )
    pump, grip_command = _commands(s)
    return (
        frames.join_asof(phases, on="log_time_ns", strategy="backward", check_sortedness=False)
        .join_asof(pump, on="log_time_ns", strategy="backward", check_sortedness=False)
        .join_asof(grip_command, on="log_time_ns", strategy="backward", check_sortedness=False)
        .with_columns(
            pl.col("phase").fill_null(""),
            pl.Series("grip_force_n", grip, dtype=pl.Float64),
            pl.col("pump_on").fill_null(False),
            pl.col("pump_flow_ml_s").fill_null(0.0),
            pl.col("grip_command_force_n").fill_null(float("nan")),
        )
    )


@dataclass(frozen=True, slots=True)
class _Selection:
    """Per tactile frame: in the stable window, its camera frame (or UNPAIRED), event flags."""

    has_window: bool
    stable: np.ndarray
    camera_index: np.ndarray
    flagged: dict[str, np.ndarray]
    keep: np.ndarray

    @property
    def paired(self) -> np.ndarray:
        return np.asarray(self.camera_index != UNPAIRED)


def _select(
    time_ns: np.ndarray,
    phases: np.ndarray,
    camera_ns: np.ndarray | None,
    s: _Streams,
    config: LabelConfig,
) -> _Selection:
    """``camera_ns`` None: a log without a camera, whose stable frames are kept unpaired."""
    window = stable_window(s.events, settle_ns=config.settle_ns)
    stable = stable_mask(window, time_ns, phases)
    camera_index = np.full(time_ns.shape, UNPAIRED, dtype=np.int64)
    if camera_ns is None:
        candidates = stable
    else:
        camera_index[stable] = pair_nearest(
            time_ns[stable], camera_ns, tolerance_ns=config.tolerance_ns
        )
        candidates = camera_index != UNPAIRED
    flagged = {
        kind: near_events(time_ns, s.events, kind=kind, window_ns=config.event_window_ns)
        & candidates
        for kind in FLAG_KINDS
    }
    any_flag = np.logical_or.reduce([flagged[k] for k in FLAG_KINDS])
    keep = candidates & ~any_flag if config.events == "exclude" else candidates.copy()
    return _Selection(window is not None, stable, camera_index, flagged, keep)


def _camera_roi(log: TrialLog, config: LabelConfig) -> list[int] | None:
    """The region frames are cut to: the log's ``camera_roi_px`` with ``--image-roi log``."""
    roi = log.metadata.camera_roi_px
    if config.image_roi == "none" or roi is None:
        return None
    ok = (
        isinstance(roi, list)
        and len(roi) == 4
        and all(isinstance(v, int) and not isinstance(v, bool) for v in roi)
        and roi[2] > 0
        and roi[3] > 0
    )
    if not ok:
        raise LogError(
            log.path,
            f"camera_roi_px {roi!r} in the trial metadata is not [x, y, width, height] in "
            "pixels; label with --image-roi none to use the whole frame",
        )
    return [int(v) for v in roi]


def _encode_images(
    log: TrialLog,
    camera: list[RawMessage],
    indices: list[int],
    config: LabelConfig,
    roi_px: list[int] | None,
) -> tuple[list[bytes], list[bool]]:
    """The re-encoded JPEGs of the frames that decode, and which did. One frame at a time."""
    images: list[bytes] = []
    good: list[bool] = []
    if not camera:  # a log without a camera: its rows have no image
        return images, [True] * len(indices)
    for cam in indices:
        try:
            jpeg = reencode_jpeg(
                log.decode(camera[cam]).data,
                size=config.image_size,
                fit=config.image_fit,
                quality=config.jpeg_quality,
                roi_px=roi_px,
            )
        except ValueError as exc:  # the region misses the frame
            raise LogError(
                log.path, f"{exc}; label with --image-roi none to use the whole frame"
            ) from None
        good.append(jpeg is not None)
        if jpeg is not None:
            images.append(jpeg)
    return images, good


def _ground_truth(log: TrialLog, s: _Streams, time_ns: np.ndarray) -> GroundTruth:
    meta = log.metadata
    return ground_truth(
        time_ns,
        scenario=meta.scenario,
        premeasured_ml=_finite(meta.premeasured_volume_ml),
        final_measured_ml=_finite(log.outcome.final_measured_volume_ml) if log.outcome else None,
        simulator=_samples(s, VolumeSample.SIMULATOR),
        scale=_samples(s, VolumeSample.SCALE),
        pump_integral=_samples(s, VolumeSample.PUMP_INTEGRAL),
        pump=PumpTrace(
            np.array(s.pump_ns, dtype=np.int64),
            np.array(s.pump_on, dtype=bool),
            np.array(s.pump_flow, dtype=np.float64),
        ),
        end_ns=log.end_time_ns,
        path=log.path,
    )


def _notes(
    log: TrialLog,
    *,
    has_window: bool,
    truth: GroundTruth,
    baseline_frames: int,
    duplicates: int,
) -> str:
    notes = [log.truncation.detail] if log.truncation is not None else []
    if log.recovery is not None:
        notes.append(
            f"rebuilt by vt-recover from {log.recovery.get('source', 'a cut-short log')}: "
            f"{log.recovery.get('messages_kept', '?')} messages, "
            f"{log.recovery.get('kept_span_s', '?')} s kept"
        )
    if not has_window:
        notes.append("no hold or fill phase: no stable window")
    if truth.note:
        notes.append(truth.note)
    if baseline_frames == 0:
        notes.append(
            f"no tactile frames in the {BASELINE_PHASE} phase: no pre-contact baseline "
            "(tactile_baseline_ut is NaN)"
        )
    elif baseline_frames < MIN_BASELINE_FRAMES:
        notes.append(
            f"pre-contact baseline from {baseline_frames} {BASELINE_PHASE} frames only "
            f"(the protocol gives at least {MIN_BASELINE_FRAMES})"
        )
    if duplicates:
        notes.append(
            f"{duplicates} duplicated tactile message{'s' if duplicates > 1 else ''} (the log "
            "time or sequence number of an earlier one) left out: each frame is paired once"
        )
    return "; ".join(notes)


def label_log(log: TrialLog, *, sha256: str, config: LabelConfig) -> LabelledTrial:
    """Label one opened trial log (see docs/dataset.md for every rule applied)."""
    meta = log.metadata
    roi_px = _camera_roi(log, config)
    s = _read_streams(log)
    frames = _frame_table(s, config.grip_window_s)
    time_ns = frames["log_time_ns"].to_numpy()
    all_tactile = np.asarray(s.tactile, dtype=np.float32).reshape(-1, N_CHANNELS)
    phases = frames["phase"].to_numpy()
    pre_contact = baseline_frames(
        phases, time_ns, contact_ns=contact_time_ns(phase_events(s.events))
    )
    n_baseline = int(pre_contact.sum())
    baseline = (
        pre_contact_baseline(all_tactile[pre_contact])
        if n_baseline
        else np.full(N_CHANNELS, np.nan, dtype=np.float32)
    )
    camera_ns = np.array([m.log_time_ns for m in s.camera], dtype=np.int64)
    has_camera = bool(s.camera)
    sel = _select(time_ns, phases, camera_ns if has_camera else None, s, config)

    flags = [",".join(k for k in FLAG_KINDS if sel.flagged[k][i]) for i in range(len(time_ns))]
    kept = frames.with_columns(
        pl.Series("camera_index", sel.camera_index), pl.Series("flags", flags, dtype=pl.String)
    ).filter(pl.Series(sel.keep))
    images, good = _encode_images(log, s.camera, kept["camera_index"].to_list(), config, roi_px)
    kept = kept.filter(pl.Series(good, dtype=pl.Boolean))
    truth = _ground_truth(log, s, kept["log_time_ns"].to_numpy())

    max_volume_ml = config.max_volume_ml if config.max_volume_ml is not None else meta.max_volume_ml
    tactile = all_tactile[kept["frame"].to_numpy()]
    n = kept.height
    baselines = np.broadcast_to(baseline, (n, N_CHANNELS))
    table = (
        kept.select(
            pl.lit(meta.trial_id).alias("trial_id"),
            pl.int_range(0, n, dtype=pl.Int32).alias("pair_index"),
            pl.col("log_time_ns"),
            pl.Series(
                "image_time_ns",
                camera_ns[kept["camera_index"].to_numpy()] if has_camera else [None] * n,
                dtype=pl.Int64,
            ),
            pl.Series("image_jpeg", images if has_camera else [None] * n, dtype=pl.Binary),
            pl.Series("tactile_ut", tactile, dtype=pl.Array(pl.Float32, N_CHANNELS)),
            pl.Series(
                "tactile_baseline_ut",
                np.ascontiguousarray(baselines),
                dtype=pl.Array(pl.Float32, N_CHANNELS),
            ),
            pl.Series("volume_ml", truth.volume_ml, dtype=pl.Float64),
            pl.Series(
                "label",
                [volume_to_label(v, max_volume_ml) for v in truth.volume_ml],
                dtype=pl.Int16,
            ),
            pl.lit(truth.source).alias("volume_source"),
            pl.col("phase"),
            pl.col("grip_force_n").cast(pl.Float32),
            pl.col("flags"),
            pl.lit(meta.scenario).alias("scenario"),
            pl.col("pump_on"),
            pl.col("pump_flow_ml_s").cast(pl.Float32),
            pl.col("grip_command_force_n").cast(pl.Float32),
        )
        .to_arrow()
        .cast(ARROW_SCHEMA)
    )

    n_stable = int(sel.stable.sum())
    n_paired = int(sel.paired.sum())
    n_unpaired = n_stable - n_paired if has_camera else 0
    excluded = int(((sel.paired if has_camera else sel.stable) & ~sel.keep).sum())
    bad_image = good.count(False)
    has_baseline = n_baseline > 0
    counts = {
        "tactile": len(s.tactile_ns) + s.bad_tactile + s.duplicate_tactile,
        "duplicate_tactile": s.duplicate_tactile,
        "bad_tactile": s.bad_tactile,
        "outside_stable": len(s.tactile_ns) - n_stable,
        "unpaired": n_unpaired,
        "paired": n_paired,
        "no_image": 0 if has_camera else n,
        **{kind: int(sel.flagged[kind].sum()) for kind in FLAG_KINDS},
        "excluded_events": excluded,
        "bad_image": bad_image,
        "pairs": n,
        "baseline_frames": n_baseline,
        "no_baseline": 0 if has_baseline else n,
    }
    entry = TrialEntry(
        trial_id=meta.trial_id,
        file=trial_file_name(meta.trial_id),
        source_log="",
        sha256=sha256,
        status=log.status,
        scenario=meta.scenario,
        n_pairs=n,
        n_tactile=counts["tactile"],
        n_unpaired=counts["unpaired"],
        n_filtered=s.duplicate_tactile
        + s.bad_tactile
        + counts["outside_stable"]
        + excluded
        + bad_image,
        pairing_rate=n_paired / n_stable if n_stable else 0.0,
        volume_source=truth.source,
        counts=counts,
        rig=meta.rig,
        container=meta.container,
        sensor_id=",".join(sorted(s.sensor_ids)),
        batch_index=meta.batch_index,
        max_volume_ml=float(max_volume_ml),
        format_version=meta.format_version,
        note=_notes(
            log,
            has_window=sel.has_window,
            truth=truth,
            baseline_frames=n_baseline,
            duplicates=s.duplicate_tactile,
        ),
        image_roi_px=roi_px,
    )
    tared = ChannelStats.of(tactile - baseline) if has_baseline else ChannelStats.empty()
    return LabelledTrial(table, entry, ChannelStats.of(tactile), tared)


def label_bytes(data: bytes, *, path: Path, sha256: str, config: LabelConfig) -> LabelledTrial:
    """Open a log held in memory (truncated logs allowed) and label it.

    Raises the :class:`schemas.errors.LogError` family for foreign, corrupt or unlabelable logs.
    """
    return label_log(read_log(data, path=path, allow_truncated=True), sha256=sha256, config=config)
