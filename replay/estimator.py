"""The estimator: a vt-train checkpoint turned into ``(image, tactile) -> volume``.

It loads the checkpoint with :func:`training.checkpoint.load_calibrated` and predicts with
:func:`training.inference.predict`, which applies the evaluation preprocessing of
:mod:`training.preprocess`; nothing here resizes, crops or normalises on its own, so what a replay
or a closed-loop fill sees is what the model was evaluated on.

Causality is the caller's side of the contract: the player (:mod:`replay.player`) and the
closed-loop fill (:mod:`replay.fill`) hand over only the newest camera frame logged before the
tactile step being estimated, the grasp's pre-contact baseline collected from the approach
(:class:`replay.baseline.BaselineTracker`, for a model on the ``tared`` tactile input) and the
newest measured grip force (for a model whose tactile branch reads it as a 28th value).

Each estimate carries the checkpoint's split-conformal interval (``ModelInfo.interval_ml`` at
``interval_level``): ``[volume - interval_ml, volume + interval_ml]`` within the labelled range
``[0, max_volume_ml]``, NaN bounds for a checkpoint without one.

The forward pass runs on an inference runtime (:mod:`training.runtimes`; default ``auto``, the
fastest one measured to keep the held-out error within 0.1 ml of float32) with a number of torch
threads; :attr:`Estimator.runtime` and :attr:`Estimator.threads` say which, and the summaries of
vt-replay and vt-fill record them. The runtime changes how the arithmetic is done, not what is
estimated from which inputs.
"""

from __future__ import annotations

import inspect
import math
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from labeling.contract import IMAGE_FITS
from schemas.errors import CheckpointError, ConfigError
from schemas.tactile import N_CHANNELS
from training.checkpoint import ModelInfo, load_calibrated
from training.inference import predict
from training.model import VisuoTactileNet
from training.novelty import Novelty
from training.preprocess import check_image_window, prepare_tactile, resize_size_for
from training.runtime_names import AUTO, PRIORITIES
from training.runtimes import Runner, build_runner

FIFO_PRIORITY = 10
"""SCHED_FIFO priority of an estimate (1-99; low, so that kernel threads stay above it)."""

GRIP_FORCE_KEYWORD = "grip_force_n"
"""The keyword :func:`training.inference.predict` takes the measured grip force by."""


@dataclass(frozen=True, slots=True)
class Estimate:
    volume_ml: float
    class_probabilities: np.ndarray | None
    """Softmax over the 10 ml bins, or None for a regression-only model."""
    latency_ns: int
    """Wall-clock time of preprocessing + inference, ns."""
    input_time_ns: int
    """Log time of the newest input used, ns."""
    low_ml: float = math.nan
    """Lower end of the checkpoint's interval around ``volume_ml`` (NaN: the checkpoint has
    none, or no volume)."""
    high_ml: float = math.nan
    """Upper end of the interval."""
    novelty: float = math.nan
    """How unlike the model's training input this observation is (:mod:`training.novelty`;
    NaN: the checkpoint has no novelty calibration, or no volume)."""
    novel: bool = False
    """``novelty`` is above the checkpoint's calibrated threshold: the estimate is not to be
    trusted."""


def _check_info(path: Path, info: ModelInfo) -> None:
    """Refuse a checkpoint whose stated input geometry or statistics cannot be used as stated."""
    if info.input_size < 8:
        raise CheckpointError(f"{path}: input size {info.input_size} px is too small")
    expected_resize = resize_size_for(info.input_size)
    if info.resize_size != expected_resize:
        raise CheckpointError(
            f"{path}: input size {info.input_size} px does not match its resize size "
            f"{info.resize_size} px (the evaluation preprocessing resizes to {expected_resize} px "
            "for that crop); the checkpoint is inconsistent, re-export it with vt-train"
        )
    if len(info.stored_size) != 2 or min(info.stored_size) < info.input_size:
        raise CheckpointError(
            f"{path}: stored image size {tuple(info.stored_size)} is smaller than the input "
            f"size {info.input_size} px"
        )
    if info.image_window_px is not None:
        try:
            check_image_window(info.image_window_px, info.stored_size)
        except ValueError as exc:
            raise CheckpointError(f"{path}: {exc}") from None
    if info.image_fit not in IMAGE_FITS:
        raise CheckpointError(
            f"{path}: image fit {info.image_fit!r} is not one the labeler writes "
            f"({', '.join(IMAGE_FITS)})"
        )
    lengths = {N_CHANNELS, info.config.tactile_inputs}
    if info.config.uses_tactile and (
        len(info.tactile_mean) not in lengths or len(info.tactile_std) != len(info.tactile_mean)
    ):
        raise CheckpointError(
            f"{path}: tactile statistics have {len(info.tactile_mean)}/{len(info.tactile_std)} "
            f"values, the tactile frame has {N_CHANNELS}"
        )
    if not (math.isfinite(info.max_volume_ml) and info.max_volume_ml > 0):
        raise CheckpointError(f"{path}: max volume {info.max_volume_ml} ml is not usable")
    if info.interval_ml is not None and not (
        isinstance(info.interval_ml, int | float) and info.interval_ml >= 0
    ):
        raise CheckpointError(
            f"{path}: interval half-width {info.interval_ml!r} ml is not a number >= 0"
        )
    if _reads_grip_force(info) and GRIP_FORCE_KEYWORD not in _predict_keywords():
        raise CheckpointError(
            f"{path}: {info.variant} reads the grip force as a 28th tactile value, which this "
            "version's training.inference.predict cannot pass on; update vt-liquid"
        )


@contextmanager
def _scheduled(priority: str) -> Iterator[None]:
    """The calling thread under SCHED_FIFO while the block runs (``fifo``), then back to the
    policy it had; nothing for ``normal``."""
    if priority != "fifo":
        yield
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
    try:
        yield
    finally:
        os.sched_setscheduler(0, policy, param)


def _check_priority(priority: str) -> None:
    if priority not in PRIORITIES:
        raise ConfigError(f"--priority {priority}: choose one of {', '.join(PRIORITIES)}")
    try:
        with _scheduled(priority):
            pass
    except PermissionError:
        raise ConfigError(
            f"--priority {priority}: SCHED_FIFO is not permitted for this user (it needs "
            "CAP_SYS_NICE, or an rtprio limit in /etc/security/limits.conf)"
        ) from None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return (text.splitlines()[0] if text else type(exc).__name__)[:160]


def _reads_grip_force(info: ModelInfo) -> bool:
    return info.config.uses_tactile and info.config.tactile_inputs == N_CHANNELS + 1


def _predict_keywords() -> set[str]:
    return set(inspect.signature(predict).parameters)


_CHECKPOINT_NAME = "model.ckpt"
_SHOWN_CHECKPOINTS = 6


def _folder_message(folder: Path) -> str:
    """What to say for a folder passed as a checkpoint: the ``model.ckpt`` files in it and up
    to two levels below (a vt-train run holds ``RUN/<variant>/model.ckpt``)."""
    found = sorted(
        p
        for pattern in (_CHECKPOINT_NAME, f"*/{_CHECKPOINT_NAME}", f"*/*/{_CHECKPOINT_NAME}")
        for p in folder.glob(pattern)
        if p.is_file()
    )
    if not found:
        return (
            f"{folder}: is a folder and holds no {_CHECKPOINT_NAME}; pass a {_CHECKPOINT_NAME} "
            "from vt-train (RUN/<variant>/model.ckpt)"
        )
    shown = ", ".join(str(p) for p in found[:_SHOWN_CHECKPOINTS])
    more = f", ... ({len(found)} in all)" if len(found) > _SHOWN_CHECKPOINTS else ""
    one = "its checkpoint" if len(found) == 1 else "one of its checkpoints"
    return f"{folder}: is a folder, not a checkpoint; pass {one}: {shown}{more}"


class Estimator:
    """A loaded model ready for single observations. Build with :meth:`load`."""

    def __init__(
        self,
        model: VisuoTactileNet,
        info: ModelInfo,
        *,
        path: Path,
        runner: Runner | None = None,
        min_latency_s: float = 0.0,
        priority: str = "normal",
    ) -> None:
        self.model = model
        self.info = info
        self.path = path
        self.runner = runner
        self.priority = priority
        """One of :data:`PRIORITIES`: how each estimate is scheduled."""
        self.min_latency_s = min_latency_s
        """Every estimate takes at least this long (wall clock, s): the latency of a slower
        computer, to see what a missed tactile period does (0: as fast as it runs)."""
        self.novelty = None if info.novelty is None else Novelty.from_dict(info.novelty)
        """The checkpoint's novelty calibration (None: it has none; every estimate's novelty
        is NaN and none is flagged)."""

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        *,
        threads: int | None = None,
        runtime: str = AUTO,
        min_latency_s: float = 0.0,
        priority: str = "normal",
    ) -> Estimator:
        """Load and check a checkpoint, build its runtime; run one warm-up prediction at its
        input size.

        ``threads``: torch intra-op threads (None keeps torch's default). ``runtime``: one of
        :data:`training.runtimes.RUNTIME_CHOICES` (ConfigError for another, or one this
        installation lacks). ``min_latency_s``: see :attr:`min_latency_s`. ``priority``: one of
        :data:`PRIORITIES` (ConfigError for ``fifo`` where it is not permitted). Raises
        :class:`CheckpointError` for a missing, foreign, other-version or inconsistent file.
        """
        path = Path(path)
        if path.is_dir():
            raise CheckpointError(_folder_message(path))
        _check_priority(priority)
        if threads is not None:
            torch.set_num_threads(threads)
        if priority == "fifo" and torch.get_num_threads() > 1:
            raise ConfigError(
                f"--priority fifo runs on one torch thread (pass --threads 1): the "
                f"{torch.get_num_threads() - 1} worker thread(s) would stay under the normal "
                "policy and hold every layer up on a busy CPU"
            )
        model, info, calibration = load_calibrated(path)
        _check_info(path, info)
        try:
            runner = build_runner(model, info, runtime, calibration=calibration)
        except ValueError as exc:
            raise ConfigError(f"--runtime {runtime}: {exc}") from None
        except RuntimeError as exc:
            raise CheckpointError(
                f"{path}: runtime {runtime} cannot run this model ({_first_line(exc)})"
            ) from None
        est = cls(
            model, info, path=path, runner=runner, min_latency_s=min_latency_s, priority=priority
        )
        est._warm_up()
        return est

    @property
    def runtime(self) -> str:
        """The runtime the forward pass runs on (``eager`` for an estimator built without one:
        the model under the checkpoint's own autocast setting)."""
        return "eager" if self.runner is None else self.runner.name

    @property
    def threads(self) -> int:
        """torch intra-op threads the estimates run with."""
        return torch.get_num_threads() if self.runner is None else self.runner.threads

    def describe(self) -> dict[str, object]:
        """What the summaries record about how the estimates were computed."""
        return {
            "runtime": self.runtime,
            "threads": self.threads,
            "priority": self.priority,
            "min_latency_s": self.min_latency_s,
        }

    @property
    def model_id(self) -> str:
        return self.info.model_id

    @property
    def uses_image(self) -> bool:
        return self.info.config.uses_image

    @property
    def uses_tactile(self) -> bool:
        return self.info.config.uses_tactile

    @property
    def needs_baseline(self) -> bool:
        """The model reads the tared tactile input: it needs the grasp's pre-contact baseline."""
        return self.uses_tactile and self.info.tactile_input == "tared"

    @property
    def reads_grip_force(self) -> bool:
        """The tactile branch reads the gripper's measured force as a 28th value."""
        return _reads_grip_force(self.info)

    @property
    def grip_window_s(self) -> float:
        """The grip force this model reads is the mean of the gripper's readings over this
        window up to the tactile frame (:mod:`schemas.grip`; the checkpoint's, 0: the newest)."""
        return float(self.info.grip_window_s)

    @property
    def interval_ml(self) -> float | None:
        """Half-width of the checkpoint's interval, ml (None: it has none)."""
        h = self.info.interval_ml
        return float(h) if h is not None and math.isfinite(h) else None

    @property
    def interval_level(self) -> float | None:
        return None if self.interval_ml is None else float(self.info.interval_level)

    def interval(self, volume_ml: float) -> tuple[float, float]:
        """``volume_ml`` +/- the checkpoint's half-width, within ``[0, max_volume_ml]``; NaN
        bounds without an interval or a volume."""
        h = self.interval_ml
        if h is None or not math.isfinite(volume_ml):
            return math.nan, math.nan
        top = self.info.max_volume_ml
        return min(max(volume_ml - h, 0.0), top), min(max(volume_ml + h, 0.0), top)

    @property
    def late_fused(self) -> bool:
        """A fused model with a volume head per branch: each branch can stand alone, so an
        unfamiliar touch leaves the image head's volume and a frozen camera the touch's."""
        cfg = self.info.config
        return cfg.modality == "fused" and cfg.fusion == "late" and cfg.has_reg

    def image_weights(self, novel: np.ndarray, camera_ok: np.ndarray) -> np.ndarray | None:
        """The image head's weight per observation of a late-fused model, in place of its own:
        0 where the camera is not to be trusted, 1 where the touch is unfamiliar (and the camera
        is), NaN (the model's own) elsewhere; None for another model."""
        if not self.late_fused:
            return None
        weights = np.where(np.asarray(novel, bool), 1.0, math.nan)
        return np.where(np.asarray(camera_ok, bool), weights, 0.0).astype(np.float32)

    @property
    def skins(self) -> list[str]:
        """The skins (``sensor_id``) the model was trained on; empty: not known."""
        return list(self.info.skins)

    def unfamiliar_skins(self, skins: set[str] | list[str] | tuple[str, ...]) -> list[str]:
        """Those of ``skins`` the model was not trained on (none when it does not read the
        skin, or its training skins are not known)."""
        if not self.uses_tactile or not self.info.skins:
            return []
        return sorted(set(skins) - set(self.info.skins) - {""})

    def novelty_of(
        self,
        tactile_ut: np.ndarray,
        baseline_ut: np.ndarray | None,
        grip_force_n: np.ndarray | float | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Novelty scores and flags of ``(N, 27)`` tactile frames (:mod:`training.novelty`),
        the input prepared as the model's tactile branch gets it; NaN and False without a
        calibration."""
        frames = np.atleast_2d(np.asarray(tactile_ut, dtype=np.float32))
        if self.novelty is None or not self.uses_tactile:
            return np.full(len(frames), math.nan), np.zeros(len(frames), bool)
        x = prepare_tactile(
            frames,
            baseline_ut if self.needs_baseline else None,
            mode=self.info.tactile_input,
            mean=self.info.tactile_mean,
            std=self.info.tactile_std,
            grip_force_n=grip_force_n if self.reads_grip_force else None,
        ).numpy()
        scores = self.novelty.scores(x)
        return scores, ~(scores <= self.novelty.threshold)

    def _warm_up(self) -> None:
        side = self.info.stored_size
        image = np.zeros((side[0], side[1], 3), np.uint8) if self.uses_image else None
        tactile = (
            np.asarray(self.info.tactile_mean[:N_CHANNELS], np.float32)
            if self.uses_tactile
            else None
        )
        baseline = np.zeros(N_CHANNELS, np.float32) if self.needs_baseline else None
        try:
            self.estimate(image, tactile, input_time_ns=0, baseline_ut=baseline, grip_force_n=1.0)
        except (RuntimeError, ValueError) as exc:
            raise CheckpointError(
                f"{self.path}: the model does not run on an observation at its input size "
                f"{'x'.join(map(str, self.info.input_hw))} px ({_first_line(exc)})"
            ) from None

    def estimate(
        self,
        image: bytes | np.ndarray | None,
        tactile_ut: np.ndarray | None,
        *,
        input_time_ns: int,
        baseline_ut: np.ndarray | None = None,
        grip_force_n: float = math.nan,
        camera_ok: bool = True,
    ) -> Estimate:
        """Volume for one observation: ``image`` JPEG bytes or BGR uint8 (None for tactile-only
        models), ``tactile_ut`` 27 values in microtesla as logged (None for vision-only models),
        ``baseline_ut`` the grasp's ``(27,)`` pre-contact baseline (used by a tared model, which
        raises ValueError without one), ``grip_force_n`` the measured grip force (used by a
        model that reads it), ``camera_ok`` False when the camera is known to be frozen (a
        late-fused model then estimates from touch alone). The preprocessing, the baseline's
        subtraction included, is :func:`training.inference.predict`'s. A late-fused model
        whose touch is flagged as novel estimates from its image head alone
        (:meth:`image_weights`); the estimate still carries the touch's novelty."""
        extra: dict[str, float] = {}
        if self.reads_grip_force:
            extra[GRIP_FORCE_KEYWORD] = float(grip_force_n)
        t0 = time.perf_counter_ns()
        novelty, novel = math.nan, False
        if tactile_ut is not None:
            scores, flags = self.novelty_of(tactile_ut, baseline_ut, grip_force_n)
            novelty, novel = float(scores[0]), bool(flags[0])
        weights = self.image_weights(np.asarray([novel]), np.asarray([camera_ok]))
        if weights is not None:
            extra["image_weight"] = float(weights[0])
        with _scheduled(self.priority):
            volume_ml, probs = predict(
                self.model,
                self.info,
                image,
                tactile_ut,
                baseline_ut=baseline_ut if self.needs_baseline else None,
                runner=self.runner,
                **extra,
            )
        latency = time.perf_counter_ns() - t0
        if self.min_latency_s > 0 and latency < self.min_latency_s * 1e9:
            time.sleep(self.min_latency_s - latency / 1e9)
            latency = time.perf_counter_ns() - t0
        low, high = self.interval(volume_ml)
        return Estimate(volume_ml, probs, latency, input_time_ns, low, high, novelty, novel)
