"""Self-describing checkpoints that load without unpickling anything.

A model checkpoint (``model.ckpt``) is a plain safetensors file, written and read with the
``safetensors`` package, so any tool that reads safetensors opens it: an 8-byte little-endian
header length, a JSON header naming every tensor's dtype, shape and byte range, then the raw
tensor bytes. The header's ``__metadata__`` holds ``format`` (``vt-liquid-model``),
``format_version``, ``info`` (the JSON of :class:`ModelInfo`: model config, input geometry,
tactile statistics, label scheme, provenance) and ``weights_sha256``, the weights' digest that
the model id's 12 hex digits begin. ``vt-replay`` needs nothing else.

A model with an image branch also carries its calibration images (format version 2): the
tensor ``calibration/images``, uint8 ``(N, 3, S, S)``, a few training frames as the network
sees them (:mod:`training.calibration`), from which the ``int8`` runtime measures its
activation ranges when it is built. They are not weights: the weights' digest and the model id
leave them out, and ``calibration_sha256`` in the metadata is their own digest. A version-1
file (no calibration images) still loads.

Loading never runs code from the file: :mod:`training.tensorfile` reads it (refusing zip
archives and pickles before anything is parsed, checking the header entry by entry) and the
weights are checked against their digest here: a damaged checkpoint is a one-line
:class:`CheckpointError`, never a model with other weights.

The training state saved after every epoch (``last.pt``, for resuming) holds optimizer buffers,
so it is written with ``torch.save`` and read only with ``torch.load(weights_only=True)``, whose
restricted unpickler refuses any object other than tensors and plain containers without
constructing it.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Final

import torch
from torch import Tensor

from schemas.errors import CheckpointError, DiskFullError
from schemas.grip import check_window
from training.model import ModelConfig, VisuoTactileNet, build_model
from training.novelty import Novelty
from training.preprocess import TACTILE_INPUTS, check_image_window, input_shape
from training.tensorfile import (
    DTYPE_NAMES,
    json_type,
    read_tensor_file_with_metadata,
    torch_load_weights_only,
    write_tensor_file,
)

CHECKPOINT_FORMAT: Final = "vt-liquid-model"
CHECKPOINT_FORMAT_VERSION: Final = 2
READABLE_FORMAT_VERSIONS: Final = (1, 2)
"""Version 2 added the calibration images; a version-1 checkpoint is the same without them."""
TRAIN_STATE_FORMAT: Final = "vt-liquid-train-state"
TRAIN_STATE_FORMAT_VERSION: Final = 1


def software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("vt-liquid")
    except PackageNotFoundError:
        return "0+unknown"


@dataclass(slots=True)
class ModelInfo:
    """What a checkpoint says about its model: enough to preprocess, run and interpret it."""

    config: ModelConfig
    variant: str
    """``<modality>-<task>``, e.g. ``fused-multi``."""
    input_size: int
    """Side of the square crop the network sees, pixels."""
    resize_size: int
    """Side the image is resized to before the centre crop, pixels."""
    stored_size: tuple[int, int]
    """(height, width) of the dataset's stored JPEGs; raw frames are fitted to this first."""
    image_fit: str
    """How the labeler fitted camera frames to ``stored_size`` (``squash`` or ``crop``)."""
    tactile_mean: list[float]
    """Per-channel mean of the training data, microtesla, schemas.tactile order."""
    tactile_std: list[float]
    bin_width_ml: float
    max_volume_ml: float
    """The regression head predicts volume / max_volume_ml; predictions are clipped to [0, max]."""
    label_rule: str
    image_mean: tuple[float, float, float]
    image_std: tuple[float, float, float]
    tactile_input: str = "raw"
    """``raw``: the 27 values as logged (the paper); ``tared``: minus the trial's pre-contact
    baseline (:func:`schemas.tactile.pre_contact_baseline`). The statistics are of that input."""
    grip_window_s: float = 0.0
    """The grip force the model reads (a 28-input tactile branch) is the mean of the gripper's
    readings over this many seconds up to the tactile frame, as the training dataset's
    ``grip_force_n`` (:mod:`schemas.grip`); 0: the newest reading."""
    image_roi_px: list[int] | None = None
    """``[x, y, width, height]`` the labeler cut camera frames to before fitting them to
    ``stored_size`` (None: the whole frame); a raw frame is cut to it the same way."""
    image_window_px: list[int] | None = None
    """``[x, y, width, height]`` of the stored-size image the network sees, unresized
    (:func:`training.preprocess.prepare_image`); None: the whole image resized to
    ``resize_size`` and centre-cropped to ``input_size`` (every checkpoint from before it)."""
    interval_ml: float | None = None
    """Half-width of the split-conformal interval at ``interval_level``, ml: the quantile of the
    absolute errors on held-out trials (cross-validation folds). None: no interval."""
    interval_level: float = 0.9
    autocast_bf16: bool = False
    """Inference runs under bf16 autocast, as the model was trained and evaluated."""
    channels_last: bool = False
    """Images are fed in channels-last memory layout (speed only; same values)."""
    format_version: int = CHECKPOINT_FORMAT_VERSION
    model_id: str = ""
    """``<variant>-<first 12 hex digits of the weights' sha256>``, set when saved."""
    preset: str = ""
    seed: int = 0
    dataset_sha256: str = ""
    """sha256 of the training dataset's manifest.json."""
    n_train_pairs: int = 0
    n_train_trials: int = 0
    epochs: int = 0
    skins: list[str] = field(default_factory=list)
    """The tactile skins (``sensor_id``) of the training trials; empty: not known."""
    novelty: dict[str, Any] | None = None
    """The novelty calibration (:class:`training.novelty.Novelty` as a dict): the training
    input's Gaussian and the threshold from held-out folds. None: the model has none."""
    parent_model_id: str = ""
    """The model this one was fine-tuned from (``vt-train --finetune``); "" for one trained
    from scratch."""
    lineage: list[dict[str, Any]] = field(default_factory=list)
    """The models a fine-tuned one descends from, nearest first: each one's ``model_id``,
    ``dataset_sha256`` (the dataset it was trained or fine-tuned on) and ``skins``; empty for
    a model trained from scratch."""
    software_version: str = field(default_factory=software_version)

    @property
    def n_classes(self) -> int:
        return self.config.n_classes

    @property
    def input_hw(self) -> tuple[int, int]:
        """(height, width) of the network's image input."""
        return input_shape(self.input_size, self.image_window_px)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["config"] = self.config.to_dict()
        return out

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> ModelInfo:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(raw) - known)
        if unknown:
            raise ValueError(f"unknown fields {unknown}")
        raw = dict(raw)
        mode = raw.get("tactile_input", "raw")
        if mode not in TACTILE_INPUTS:
            raise ValueError(f"tactile input {mode!r}, this software knows {list(TACTILE_INPUTS)}")
        check_window(raw.get("grip_window_s", 0.0))
        roi = raw.get("image_roi_px")
        if roi is not None and not (
            isinstance(roi, list) and len(roi) == 4 and all(isinstance(v, int) for v in roi)
        ):
            raise ValueError(f"camera region {roi!r} is not [x, y, width, height]")
        window = raw.get("image_window_px")
        if window is not None:
            if not (isinstance(window, list) and all(isinstance(v, int) for v in window)):
                raise ValueError(f"image window {window!r} is not [x, y, width, height]")
            check_image_window(window, raw["stored_size"])
        if raw.get("novelty") is not None:
            Novelty.from_dict(raw["novelty"])  # ValueError for a damaged calibration
        raw["config"] = ModelConfig.from_dict(raw["config"])
        raw["stored_size"] = tuple(raw["stored_size"])
        raw["image_mean"] = tuple(raw["image_mean"])
        raw["image_std"] = tuple(raw["image_std"])
        return cls(**raw)


# -- model checkpoints -------------------------------------------------------------------------

DIGEST_KEY: Final = "weights_sha256"
"""The ``__metadata__`` key of the weights' full sha256 (:func:`tensors_digest`)."""
CALIBRATION_KEY: Final = "calibration/images"
"""The tensor name of the calibration images (no module of the model has this name)."""
CALIBRATION_DIGEST_KEY: Final = "calibration_sha256"


def tensors_digest(tensors: dict[str, Tensor]) -> str:
    """sha256 over the tensors in name order: each name, then its raw bytes (C order)."""
    h = hashlib.sha256()
    for name, t in sorted(tensors.items()):
        h.update(name.encode())
        h.update(t.detach().to("cpu").contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def weights_digest(model: torch.nn.Module) -> str:
    """:func:`tensors_digest` of the model's state dict (parameters and buffers)."""
    return tensors_digest(dict(model.state_dict()))


def save_checkpoint(
    path: Path, model: VisuoTactileNet, info: ModelInfo, *, calibration: Tensor | None = None
) -> ModelInfo:
    """Write ``model`` and ``info`` to ``path``; returns the info with ``model_id`` filled in.

    The header's metadata holds the weights' full sha256 (``weights_sha256``); the model id
    carries its first 12 hex digits. Both are checked on load. ``calibration``: the model's
    calibration images, uint8 ``(N, 3, height, width)`` of :attr:`ModelInfo.input_hw` (ValueError for another
    shape or dtype, or for a model without an image branch), stored beside the weights."""
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    digest = tensors_digest(tensors)
    info.model_id = f"{info.variant}-{digest[:12]}"
    info.format_version = CHECKPOINT_FORMAT_VERSION
    metadata = {
        "format": CHECKPOINT_FORMAT,
        "format_version": str(CHECKPOINT_FORMAT_VERSION),
        "info": json.dumps(info.to_dict(), sort_keys=True),
        DIGEST_KEY: digest,
    }
    if calibration is not None:
        images = calibration.detach().to("cpu").contiguous()
        _check_calibration(images, info, Path(path))
        tensors[CALIBRATION_KEY] = images
        metadata[CALIBRATION_DIGEST_KEY] = tensors_digest({CALIBRATION_KEY: images})
    write_tensor_file(Path(path), tensors, metadata)
    return info


def _check_calibration(images: Tensor, info: ModelInfo, path: Path) -> None:
    height, width = info.input_hw
    if not info.config.uses_image:
        raise ValueError(f"{path}: a {info.variant} model reads no images to calibrate on")
    if (
        images.dtype != torch.uint8
        or images.ndim != 4
        or images.shape[0] < 1
        or tuple(images.shape[1:]) != (3, height, width)
    ):
        raise ValueError(
            f"{path}: calibration images are {DTYPE_NAMES.get(images.dtype, images.dtype)} "
            f"{tuple(images.shape)}, not uint8 (N, 3, {height}, {width})"
        )


_MODEL_ID_DIGEST: Final = re.compile(r"-([0-9a-f]{12})$")


def _verify_digest(
    path: Path, info: ModelInfo, meta: dict[str, str], tensors: dict[str, Tensor]
) -> None:
    """The weights read must be the weights saved: their sha256 against the full digest in the
    metadata, or, in a checkpoint from before it was stored, against the model id's 12 hex."""
    got = tensors_digest(tensors)
    match = _MODEL_ID_DIGEST.search(info.model_id)
    stored = meta.get(DIGEST_KEY)
    if stored is not None:
        if not re.fullmatch(r"[0-9a-f]{64}", stored):
            raise CheckpointError(f"{path}: header {DIGEST_KEY} {stored[:80]!r} is not a sha256")
        if got != stored:
            raise CheckpointError(
                f"{path}: the weights are damaged (sha256 {got[:12]}..., the checkpoint says "
                f"{stored[:12]}...); retrain or restore the file"
            )
        if match is None or match.group(1) != stored[:12]:
            raise CheckpointError(
                f"{path}: model id {info.model_id!r} does not carry the weights' digest "
                f"{stored[:12]}; the checkpoint info is damaged"
            )
        return
    if match is None:
        raise CheckpointError(
            f"{path}: neither a weights digest nor a model id ending in one "
            f"({info.model_id!r}); cannot verify the weights"
        )
    if got[:12] != match.group(1):
        raise CheckpointError(
            f"{path}: the weights are damaged (sha256 {got[:12]}..., the model id "
            f"{info.model_id} says {match.group(1)}...); retrain or restore the file"
        )


def read_info(path: Path) -> tuple[ModelInfo, dict[str, Tensor]]:
    """The checkpoint's :class:`ModelInfo` and its weights, checked for format, version and the
    weights' digest (the calibration images, checked as well, are left out)."""
    info, tensors, _ = read_checkpoint(Path(path))
    return info, tensors


def read_checkpoint(path: Path) -> tuple[ModelInfo, dict[str, Tensor], Tensor | None]:
    """:func:`read_info`, and the calibration images (None in a checkpoint without them)."""
    path = Path(path)
    tensors, meta = read_tensor_file_with_metadata(path)
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{path}: not a vt-liquid model checkpoint (format {meta.get('format')!r})"
        )
    version = meta.get("format_version", "?")
    if version not in {str(v) for v in READABLE_FORMAT_VERSIONS}:
        raise CheckpointError(
            f"{path}: checkpoint format version {version}, this software reads versions "
            f"{' and '.join(str(v) for v in READABLE_FORMAT_VERSIONS)}; retrain with this "
            "vt-train or use a matching vt-liquid"
        )
    try:
        raw = json.loads(meta["info"])
        if not isinstance(raw, dict):
            raise TypeError(f"info is a {json_type(raw)}, not an object")
        info = ModelInfo.from_dict(raw)
    except (KeyError, ValueError, TypeError, AttributeError, RecursionError) as exc:
        raise CheckpointError(f"{path}: checkpoint info is unreadable ({exc})") from None
    if not isinstance(info.model_id, str) or not isinstance(info.variant, str):
        raise CheckpointError(f"{path}: checkpoint info is unreadable (model id or variant)")
    calibration = _calibration(path, info, meta, tensors.pop(CALIBRATION_KEY, None))
    _verify_digest(path, info, meta, tensors)
    return info, tensors, calibration


def _calibration(
    path: Path, info: ModelInfo, meta: dict[str, str], images: Tensor | None
) -> Tensor | None:
    """The stored calibration images, checked against their digest, shape and dtype."""
    stored = meta.get(CALIBRATION_DIGEST_KEY)
    if images is None:
        if stored is not None:
            raise CheckpointError(f"{path}: {CALIBRATION_DIGEST_KEY} without calibration images")
        return None
    if stored is None or tensors_digest({CALIBRATION_KEY: images}) != stored:
        raise CheckpointError(
            f"{path}: the calibration images are damaged (their sha256 does not match the "
            "checkpoint's); retrain or restore the file"
        )
    try:
        _check_calibration(images, info, path)
    except ValueError as exc:
        raise CheckpointError(str(exc)) from None
    return images


def load_checkpoint(
    path: Path, *, device: str | torch.device = "cpu"
) -> tuple[VisuoTactileNet, ModelInfo]:
    """Rebuild the model a checkpoint describes, in eval mode on ``device``.

    Raises :class:`CheckpointError` for a missing, foreign, pickled, other-version, damaged or
    inconsistent file.
    """
    model, info, _ = load_calibrated(path, device=device)
    return model, info


def load_calibrated(
    path: Path, *, device: str | torch.device = "cpu"
) -> tuple[VisuoTactileNet, ModelInfo, Tensor | None]:
    """:func:`load_checkpoint`, and the checkpoint's calibration images (uint8
    ``(N, 3, S, S)`` on the CPU; None in a checkpoint without them)."""
    info, tensors, calibration = read_checkpoint(Path(path))
    try:
        model = build_model(info.config, initialise=False)
    except (ValueError, TypeError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: the model it describes cannot be built ({exc})") from None
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    wrong = [k for k in expected if k in tensors and tensors[k].shape != expected[k].shape]
    retyped = [k for k in expected if k in tensors and tensors[k].dtype != expected[k].dtype]
    if missing or unexpected or wrong:
        raise CheckpointError(
            f"{path}: weights do not match the {info.variant} model it describes "
            f"(missing {missing[:3]}, unexpected {unexpected[:3]}, wrong shape {wrong[:3]})"
        )
    if retyped:
        k = retyped[0]
        raise CheckpointError(
            f"{path}: weights do not match the {info.variant} model it describes "
            f"({len(retyped)} tensors of another dtype, e.g. {k} is "
            f"{DTYPE_NAMES.get(tensors[k].dtype, tensors[k].dtype)}, the model's "
            f"{DTYPE_NAMES.get(expected[k].dtype, expected[k].dtype)})"
        )
    model.load_state_dict(tensors, strict=True, assign=True)
    return model.to(device).eval(), info, calibration


# -- training state (resume) -------------------------------------------------------------------


def save_train_state(path: Path, state: dict[str, Any]) -> None:
    """Write the resumable training state atomically (``torch.save`` of tensors and plain data)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    payload = {"format": TRAIN_STATE_FORMAT, "format_version": TRAIN_STATE_FORMAT_VERSION, **state}
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    except OSError as exc:
        raise DiskFullError(f"{path}: cannot write ({exc.strerror or exc})") from None
    except RuntimeError as exc:  # torch.save's zip writer reports a failed write this way
        raise DiskFullError(f"{path}: cannot write ({str(exc).splitlines()[0][:160]})") from None
    finally:
        tmp.unlink(missing_ok=True)


def load_train_state(path: Path) -> dict[str, Any]:
    """Read a state written by :func:`save_train_state`; refuses pickled objects and other versions."""
    state = torch_load_weights_only(Path(path))
    if not isinstance(state, dict) or state.get("format") != TRAIN_STATE_FORMAT:
        raise CheckpointError(f"{path}: not a vt-liquid training state")
    if state.get("format_version") != TRAIN_STATE_FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: training state version {state.get('format_version')}, "
            f"this software reads {TRAIN_STATE_FORMAT_VERSION}"
        )
    return state
