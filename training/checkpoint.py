"""Self-describing checkpoints that load without unpickling anything.

A model checkpoint (``model.ckpt``) is a file in the safetensors layout: an 8-byte little-endian
header length, a JSON header naming every tensor's dtype, shape and byte range, then the raw
tensor bytes. The header's ``__metadata__`` holds ``format`` (``vt-liquid-model``),
``format_version`` and ``info``: the JSON of :class:`ModelInfo` (model config, input geometry,
tactile statistics, label scheme, provenance). ``vt-replay`` needs nothing else. Because the
layout is plain data, loading never runs code from the file; a pickle (``torch.save``) or zip
file is refused before anything is parsed.

The training state saved after every epoch (``last.pt``, for resuming) holds optimizer buffers,
so it is written with ``torch.save`` and read only with ``torch.load(weights_only=True)``, whose
restricted unpickler refuses any object other than tensors and plain containers without
constructing it.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Final

import torch
from torch import Tensor

from schemas.errors import CheckpointError
from training.model import ModelConfig, VisuoTactileNet, build_model
from training.preprocess import TACTILE_INPUTS

CHECKPOINT_FORMAT: Final = "vt-liquid-model"
CHECKPOINT_FORMAT_VERSION: Final = 1
TRAIN_STATE_FORMAT: Final = "vt-liquid-train-state"
TRAIN_STATE_FORMAT_VERSION: Final = 1

_MAX_HEADER_BYTES: Final = 64 * 1024 * 1024
_DTYPES: Final[dict[str, torch.dtype]] = {
    "F64": torch.float64,
    "F32": torch.float32,
    "F16": torch.float16,
    "BF16": torch.bfloat16,
    "I64": torch.int64,
    "I32": torch.int32,
    "I16": torch.int16,
    "I8": torch.int8,
    "U8": torch.uint8,
    "BOOL": torch.bool,
}
_DTYPE_NAMES: Final = {v: k for k, v in _DTYPES.items()}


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
    image_roi_px: list[int] | None = None
    """``[x, y, width, height]`` the labeler cut camera frames to before fitting them to
    ``stored_size`` (None: the whole frame); a raw frame is cut to it the same way."""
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
    software_version: str = field(default_factory=software_version)

    @property
    def n_classes(self) -> int:
        return self.config.n_classes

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
        roi = raw.get("image_roi_px")
        if roi is not None and not (
            isinstance(roi, list) and len(roi) == 4 and all(isinstance(v, int) for v in roi)
        ):
            raise ValueError(f"camera region {roi!r} is not [x, y, width, height]")
        raw["config"] = ModelConfig.from_dict(raw["config"])
        raw["stored_size"] = tuple(raw["stored_size"])
        raw["image_mean"] = tuple(raw["image_mean"])
        raw["image_std"] = tuple(raw["image_std"])
        return cls(**raw)


# -- the safetensors layout --------------------------------------------------------------------


def _atomic_write(path: Path, chunks: list[bytes]) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            for chunk in chunks:
                f.write(chunk)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_tensor_file(path: Path, tensors: dict[str, Tensor], metadata: dict[str, str]) -> None:
    """Write ``tensors`` in the safetensors layout (atomically: temporary name, then rename)."""
    # widest dtypes first keeps every tensor's offset aligned to its element size
    order = sorted(tensors, key=lambda k: (-tensors[k].element_size(), k))
    header: dict[str, Any] = {"__metadata__": metadata}
    blobs: list[bytes] = []
    offset = 0
    for name in order:
        t = tensors[name].detach().to("cpu").contiguous()
        if t.dtype not in _DTYPE_NAMES:
            raise CheckpointError(f"{name}: dtype {t.dtype} cannot be stored")
        blob = t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b""
        header[name] = {
            "dtype": _DTYPE_NAMES[t.dtype],
            "shape": list(t.shape),
            "data_offsets": [offset, offset + len(blob)],
        }
        blobs.append(blob)
        offset += len(blob)
    head = json.dumps(header, separators=(",", ":")).encode()
    head += b" " * (-len(head) % 8)
    _atomic_write(Path(path), [struct.pack("<Q", len(head)), head, *blobs])


def _is_pickle(prefix: bytes) -> bool:
    """A ``torch.save`` zip or a raw pickle, from a file's first 9 bytes. A tensor file starts
    with its 8-byte header length and then the JSON header's ``{``; its first byte alone can be
    0x80 (a header of 128 + 256k bytes), as a pickle's protocol mark is."""
    if prefix.startswith(b"PK\x03\x04"):
        return True
    return prefix[:1] == b"\x80" and prefix[8:9] != b"{"


def _refuse_foreign(path: Path, prefix: bytes) -> None:
    if prefix.startswith(b"PK\x03\x04"):
        raise CheckpointError(
            f"{path}: is a torch.save (zip/pickle) file; refusing to unpickle it "
            "(vt-liquid checkpoints are plain tensor files)"
        )
    if _is_pickle(prefix):
        raise CheckpointError(f"{path}: is a pickle; refusing to unpickle it")


def read_tensor_file_with_metadata(path: Path) -> tuple[dict[str, Tensor], dict[str, str]]:
    """Read a safetensors-layout file; never unpickles. Raises CheckpointError on anything odd."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read ({exc.strerror})") from None
    if len(data) < 8:
        raise CheckpointError(f"{path}: {len(data)} bytes, too short to be a checkpoint")
    _refuse_foreign(path, data[:9])
    (n,) = struct.unpack("<Q", data[:8])
    if n > min(_MAX_HEADER_BYTES, len(data) - 8):
        raise CheckpointError(f"{path}: header length {n} exceeds the file; not a checkpoint")
    try:
        header = json.loads(data[8 : 8 + n])
        if not isinstance(header, dict):
            raise ValueError("header is not an object")
    except (ValueError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: unreadable header ({exc})") from None
    metadata = header.pop("__metadata__", None) or {}
    body = memoryview(data)[8 + n :]
    tensors: dict[str, Tensor] = {}
    for name, spec in header.items():
        try:
            dtype = _DTYPES[spec["dtype"]]
            shape = [int(s) for s in spec["shape"]]
            begin, end = (int(x) for x in spec["data_offsets"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{path}: tensor {name!r} has a bad entry ({exc})") from None
        numel = 1
        for s in shape:
            numel *= s
        itemsize = torch.empty(0, dtype=dtype).element_size()
        if not (0 <= begin <= end <= len(body)) or end - begin != numel * itemsize:
            raise CheckpointError(
                f"{path}: tensor {name!r} byte range [{begin}, {end}) is inconsistent"
            )
        buf = bytearray(body[begin:end])  # a private, aligned, writable copy
        flat = torch.frombuffer(buf, dtype=dtype) if numel else torch.empty(0, dtype=dtype)
        tensors[name] = flat.reshape(shape)
    return tensors, {str(k): str(v) for k, v in metadata.items()}


def read_tensor_file(path: Path) -> dict[str, Tensor]:
    """A state dict from a ``.safetensors``-layout file or a ``torch.save`` file of tensors.

    ``torch.save`` files are read with ``weights_only=True``: anything but tensors and plain
    containers is refused without being constructed.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such file")
    with open(path, "rb") as f:
        prefix = f.read(9)
    if _is_pickle(prefix):
        state = _torch_load_weights_only(path)
        if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
            raise CheckpointError(f"{path}: not a state dict of tensors")
        return {str(k): v for k, v in state.items()}
    return read_tensor_file_with_metadata(path)[0]


def _torch_load_weights_only(path: Path) -> Any:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # the restricted unpickler raises several types
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(
            f"{path}: refused (weights-only load failed: {first[:160]})"
        ) from None


# -- model checkpoints -------------------------------------------------------------------------


def weights_digest(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().to("cpu").contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def save_checkpoint(path: Path, model: VisuoTactileNet, info: ModelInfo) -> ModelInfo:
    """Write ``model`` and ``info`` to ``path``; returns the info with ``model_id`` filled in."""
    info.model_id = f"{info.variant}-{weights_digest(model)[:12]}"
    info.format_version = CHECKPOINT_FORMAT_VERSION
    metadata = {
        "format": CHECKPOINT_FORMAT,
        "format_version": str(CHECKPOINT_FORMAT_VERSION),
        "info": json.dumps(info.to_dict(), sort_keys=True),
    }
    write_tensor_file(Path(path), dict(model.state_dict()), metadata)
    return info


def read_info(path: Path) -> tuple[ModelInfo, dict[str, Tensor]]:
    """The checkpoint's :class:`ModelInfo` and its tensors, checked for format and version."""
    tensors, meta = read_tensor_file_with_metadata(Path(path))
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{path}: not a vt-liquid model checkpoint (format {meta.get('format')!r})"
        )
    version = meta.get("format_version", "?")
    if version != str(CHECKPOINT_FORMAT_VERSION):
        raise CheckpointError(
            f"{path}: checkpoint format version {version}, this software reads version "
            f"{CHECKPOINT_FORMAT_VERSION}; retrain with this vt-train or use a matching vt-liquid"
        )
    try:
        info = ModelInfo.from_dict(json.loads(meta["info"]))
    except (KeyError, ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: checkpoint info is unreadable ({exc})") from None
    return info, tensors


def load_checkpoint(
    path: Path, *, device: str | torch.device = "cpu"
) -> tuple[VisuoTactileNet, ModelInfo]:
    """Rebuild the model a checkpoint describes, in eval mode on ``device``.

    Raises :class:`CheckpointError` for a missing, foreign, pickled, other-version or
    inconsistent file.
    """
    info, tensors = read_info(Path(path))
    model = build_model(info.config)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    wrong = [k for k in expected if k in tensors and tensors[k].shape != expected[k].shape]
    if missing or unexpected or wrong:
        raise CheckpointError(
            f"{path}: weights do not match the {info.variant} model it describes "
            f"(missing {missing[:3]}, unexpected {unexpected[:3]}, wrong shape {wrong[:3]})"
        )
    model.load_state_dict(tensors, strict=True)
    return model.to(device).eval(), info


# -- training state (resume) -------------------------------------------------------------------


def save_train_state(path: Path, state: dict[str, Any]) -> None:
    """Write the resumable training state atomically (``torch.save`` of tensors and plain data)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    payload = {"format": TRAIN_STATE_FORMAT, "format_version": TRAIN_STATE_FORMAT_VERSION, **state}
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def load_train_state(path: Path) -> dict[str, Any]:
    """Read a state written by :func:`save_train_state`; refuses pickled objects and other versions."""
    state = _torch_load_weights_only(Path(path))
    if not isinstance(state, dict) or state.get("format") != TRAIN_STATE_FORMAT:
        raise CheckpointError(f"{path}: not a vt-liquid training state")
    if state.get("format_version") != TRAIN_STATE_FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: training state version {state.get('format_version')}, "
            f"this software reads {TRAIN_STATE_FORMAT_VERSION}"
        )
    return state
