"""Synthetic trial logs for the labeling tests and benchmark, written with the real writer.

Not a simulator: a scripted trial (approach, close, lift, hold[, fill, hold], release, done) at
the nominal rates, with camera jitter, an optional camera gap, a slip event, duplicated tactile
messages, a camera region in the metadata, and the ground truth each rig kind records. Everything is seeded; the returned :class:`Synth` says what was
written, so tests compute their expectations from it independently of the labeler.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from recorder.writer import TrialWriter
from schemas import topics as T
from schemas.messages import (
    CompressedImage,
    GripperCommand,
    GripperState,
    PumpState,
    TactileFrame,
    TrialEvent,
    VolumeSample,
)
from schemas.metadata import TrialMetadata, TrialOutcome
from tests.support.logs import START_NS

MS = 1_000_000
S = 1_000_000_000
GRIP_COMMAND_N = 15.0
"""The force the scripted close commands (released at 0 N)."""


@dataclass(slots=True)
class Synth:
    path: Path
    trial_id: str
    phases: list[tuple[int, str]] = field(default_factory=list)
    camera_ns: list[int] = field(default_factory=list)
    tactile_ns: list[int] = field(default_factory=list)
    tactile: list[list[float]] = field(default_factory=list)
    truth_ns: list[int] = field(default_factory=list)
    truth_ml: list[float] = field(default_factory=list)
    slip_ns: list[int] = field(default_factory=list)
    pump: list[tuple[int, bool, float]] = field(default_factory=list)
    grip_commands: list[tuple[int, float]] = field(default_factory=list)
    """(log time, commanded force): the close and release commands."""
    final_ml: float | None = None
    duplicates: int = 0
    """Tactile messages written a second time (not in ``tactile_ns``/``tactile``)."""
    frames: list[bytes] = field(default_factory=list)
    """The camera frames' JPEG bytes, in ``camera_ns`` order."""

    def baseline(self) -> np.ndarray:
        """The expected pre-contact baseline: the median of the approach phase's frames."""
        approach = [
            self.tactile[i]
            for i, t in enumerate(self.tactile_ns)
            if any(ph == "approach" and pt <= t for pt, ph in self.phases)
            and t < next(pt for pt, ph in self.phases if ph != "approach")
        ]
        if not approach:
            return np.full(27, np.nan, np.float32)
        return np.median(np.array(approach, np.float64), axis=0).astype(np.float32)


def cup_image(volume_ml: float, *, size: tuple[int, int], seed: int, i: int) -> np.ndarray:
    """A drawn scene: a cup in the middle of the frame, filled in proportion to the volume."""
    w, h = size
    rng = np.random.default_rng(seed * 100_003 + i)
    img = np.full((h, w, 3), 90, np.uint8)
    img[: h // 3] = (150, 140, 130)
    x0, x1, y0, y1 = int(w * 0.4), int(w * 0.6), int(h * 0.3), int(h * 0.85)
    cv2.rectangle(img, (x0, y0), (x1, y1), (230, 230, 230), 2)
    level = y1 - int((y1 - y0) * min(volume_ml, 150.0) / 150.0)
    cv2.rectangle(img, (x0 + 2, level), (x1 - 2, y1 - 2), (200, 120, 40), -1)
    noise = rng.integers(0, 6, size=img.shape, dtype=np.uint8)
    return np.asarray(cv2.add(img, noise))


def jpeg(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    assert ok
    return buf.tobytes()


def write_trial(
    path: Path,
    *,
    trial_id: str = "trial_0000",
    scenario: str = "static",
    rig: str = "sim",
    volume_ml: float = 42.0,
    hold_s: float = 3.0,
    fill_s: float = 2.0,
    flow_ml_s: float = 10.0,
    final_scale: float = 1.05,
    image_size: tuple[int, int] = (160, 120),
    camera_gap: tuple[float, float] | None = None,
    slip_at_s: float | None = None,
    seed: int = 0,
    close: bool = True,
    tactile_offset_ns: int = 11 * MS,
    ground_truth_stream: bool | None = None,
    premeasured: bool = True,
    frames: Sequence[bytes] | None = None,
    camera_drop: frozenset[int] = frozenset(),
    camera_jitter_ms: int = 3,
    approach_s: float | None = 0.6,
    camera_roi_px: list[int] | None = None,
    duplicate_tactile: dict[int, str] | None = None,
    keep_frames: bool = False,
) -> Synth:
    """Write one trial. Times in seconds are relative to the start of the hold phase.

    ``rig="hardware"``: no simulator ground truth; a fill trial's final measured volume is
    the pumped volume times ``final_scale`` (a pump calibration error the labeler corrects).
    ``camera_gap``: (from, to) seconds with no camera frames. ``close=False``: the log is left
    as the crash-safe writer leaves it when the process dies (renamed to ``path``).
    ``frames``: JPEGs to cycle through instead of drawing each frame (fast, for benchmarks).
    ``camera_drop``: indices of camera frames not written (dropped frames).
    ``approach_s``: the approach phase's length (6 tactile frames by default); None: the log
    has no approach phase (as an old log), so no pre-contact baseline.
    ``duplicate_tactile``: tactile frame index -> ``"time"`` (written twice at the same log
    time) or ``"sequence"`` (written again 1 ms later with the same sequence number).
    ``keep_frames``: record every camera frame's bytes in :attr:`Synth.frames`.
    """
    rng = np.random.default_rng(seed)
    gt = (rig == "sim") if ground_truth_stream is None else ground_truth_stream
    plan: list[tuple[str, float]] = [("close", 0.3), ("lift", 0.5)]
    if approach_s is not None:
        plan.insert(0, ("approach", approach_s))
    if scenario == "fill":
        plan += [("hold", 0.6), ("fill", fill_s), ("hold", max(hold_s - 0.6, 0.2))]
    else:
        plan += [("hold", hold_s)]
    plan += [("release", 0.4), ("done", 0.1)]
    synth = Synth(path=path, trial_id=trial_id)
    t = START_NS
    for phase, dur in plan:
        synth.phases.append((t, phase))
        t += round(dur * S)
    end_ns = t
    hold0 = next(pt for pt, ph in synth.phases if ph == "hold")
    fill = [(pt, ph) for pt, ph in synth.phases if ph == "fill"]
    fill0 = fill[0][0] if fill else None
    fill1 = fill0 + round(fill_s * S) if fill0 is not None else None

    def volume_at(tn: int) -> float:
        if fill0 is None or fill1 is None or tn <= fill0:
            return volume_ml
        return volume_ml + flow_ml_s * (min(tn, fill1) - fill0) / S

    path.parent.mkdir(parents=True, exist_ok=True)
    meta = TrialMetadata(
        trial_id=trial_id,
        rig=rig,
        scenario=scenario,  # type: ignore[arg-type]
        premeasured_volume_ml=volume_ml if premeasured else None,
        seed=seed,
        start_time_ns=START_NS,
        container="cup_a",
        camera_roi_px=camera_roi_px,
    )
    writer = TrialWriter(path, meta, flush_interval_s=0.25, fsync=False)
    messages: list[tuple[int, int, str, object]] = []  # (time, order, topic, msg)

    def put(tn: int, topic: str, msg: object) -> None:
        messages.append((tn, len(messages), topic, msg))

    for pt, ph in synth.phases:
        put(pt, T.EVENTS, TrialEvent(event_time_ns=pt, kind=TrialEvent.PHASE, phase=ph))
    for pt, ph in synth.phases:
        force = {"close": GRIP_COMMAND_N, "release": 0.0}.get(ph)
        if force is not None:
            synth.grip_commands.append((pt, force))
            cmd = GripperCommand(
                command_time_ns=pt, position_m=0.0 if force else 0.08, force_n=force
            )
            put(pt, T.GRIPPER_COMMAND, cmd)
    if slip_at_s is not None:
        st = hold0 + round(slip_at_s * S)
        synth.slip_ns.append(st)
        put(st, T.EVENTS, TrialEvent(event_time_ns=st, kind=TrialEvent.SLIP, text="slip"))
    n_cam = (end_ns - START_NS) * 30 // S
    for i in range(n_cam):
        jitter = int(rng.integers(-camera_jitter_ms * MS, camera_jitter_ms * MS + 1))
        tn = START_NS + i * S // 30 + jitter
        rel = (tn - hold0) / S
        if i in camera_drop or (camera_gap is not None and camera_gap[0] <= rel < camera_gap[1]):
            continue
        if frames:
            data = frames[i % len(frames)]
        else:
            data = jpeg(cup_image(volume_at(tn), size=image_size, seed=seed, i=i))
        put(tn, T.CAMERA, CompressedImage(frame_id="camera", format="jpeg", data=data))
        synth.camera_ns.append(tn)
        if keep_frames:
            synth.frames.append(data)
    n_tac = (end_ns - START_NS) * 10 // S
    for k in range(n_tac):
        tn = START_NS + k * S // 10 + tactile_offset_ns
        closing = next(pt for pt, ph in synth.phases if ph == "close")
        grip = 0.0 if tn < closing else 12.0
        flux = (10.0 * np.arange(27) + 0.05 * k + grip + rng.normal(0, 0.5, 27)).astype(np.float32)
        synth.tactile_ns.append(tn)
        synth.tactile.append([float(v) for v in flux])
        frame = TactileFrame(
            capture_time_ns=tn, sensor_id="skin0", sequence=k, flux_ut=flux.tolist()
        )
        put(tn, T.TACTILE, frame)
        again = (duplicate_tactile or {}).get(k)
        if again is not None:
            put(tn if again == "time" else tn + MS, T.TACTILE, frame)
            synth.duplicates += 1
        put(
            tn + 2 * MS,
            T.GRIPPER_STATE,
            GripperState(capture_time_ns=tn, position_m=0.04, force_n=grip),
        )
        if gt:
            v = volume_at(tn + 3 * MS)
            synth.truth_ns.append(tn + 3 * MS)
            synth.truth_ml.append(v)
            put(
                tn + 3 * MS,
                T.GROUND_TRUTH,
                VolumeSample(sample_time_ns=tn, volume_ml=v, source=VolumeSample.SIMULATOR),
            )
    put(
        START_NS,
        T.PUMP_STATE,
        PumpState(capture_time_ns=START_NS, on=False, commanded_flow_ml_s=flow_ml_s),
    )
    synth.pump.append((START_NS, False, flow_ml_s))
    if fill0 is not None and fill1 is not None:
        for tn, on in ((fill0, True), (fill1, False)):
            put(
                tn,
                T.PUMP_STATE,
                PumpState(capture_time_ns=tn, on=on, commanded_flow_ml_s=flow_ml_s),
            )
            synth.pump.append((tn, on, flow_ml_s))
    messages.sort(key=lambda m: (m[0], m[1]))
    for tn, _, topic, msg in messages:
        writer.write(topic, msg, log_time_ns=tn, publish_time_ns=tn)
    if scenario == "fill":
        pumped = flow_ml_s * fill_s
        synth.final_ml = volume_ml + pumped * (final_scale if rig == "hardware" else 1.0)
    else:
        synth.final_ml = volume_ml
    if close:
        writer.close(
            TrialOutcome(
                status="complete", final_measured_volume_ml=synth.final_ml, end_time_ns=end_ns
            )
        )
    else:
        writer.abandon().rename(path)
    return synth


def write_trials(folder: Path, n: int, **kwargs: object) -> list[Synth]:
    """``n`` static/fill trials with varied volumes (every third a fill)."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(n):
        scenario = "fill" if i % 3 == 2 else "static"
        out.append(
            write_trial(
                folder / f"trial_{i:04d}.mcap",
                trial_id=f"trial_{i:04d}",
                scenario=scenario,
                volume_ml=float(5 + (i * 37) % 120),
                seed=i,
                **kwargs,  # type: ignore[arg-type]
            )
        )
    return out
