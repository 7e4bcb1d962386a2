"""Self-describing checkpoints that load without unpickling anything.

A model checkpoint (``model.ckpt``) is a plain safetensors file, written and read with the
``safetensors`` package, so any tool that reads safetensors opens it: an 8-byte little-endian
header length, a JSON header naming every tensor's dtype, shape and byte range, then the raw
tensor bytes. The header's ``__metadata__`` holds ``format`` (``vt-liquid-model``),
``format_version``, ``info`` (the JSON of :class:`ModelInfo`: model config, input geometry,
tactile statistics, label scheme, provenance) and ``weights_sha256``, the weights' digest that
the model id's 12 hex digits begin. ``vt-replay`` needs nothing else.

Loading never runs code from the file. What a file is comes from what each format allows
(:func:`file_kind`): a header length that fits the file followed by a JSON object is a tensor
file; a zip archive (``torch.save``) or a pickle protocol mark is refused before anything is
parsed. The header is checked entry by entry (types, shapes, byte ranges tiling the data
section exactly), only the bytes it describes are read, and the weights are checked against
their digest: a damaged checkpoint is a one-line :class:`CheckpointError`, never a model with
other weights.

The training state saved after every epoch (``last.pt``, for resuming) holds optimizer buffers,
so it is written with ``torch.save`` and read only with ``torch.load(weights_only=True)``, whose
restricted unpickler refuses any object other than tensors and plain containers without
constructing it.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import re
import struct
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Final

import safetensors
import safetensors.torch
import torch
from torch import Tensor

from schemas.errors import CheckpointError, DiskFullError
from schemas.files import FileReadError, open_regular, read_regular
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
_ITEMSIZE: Final = {k: torch.empty(0, dtype=v).element_size() for k, v in _DTYPES.items()}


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
    """Write ``chunks`` to ``path`` under a temporary name, fsync, then rename. A failed write
    (a full disk) leaves whatever ``path`` held before untouched and raises
    :class:`DiskFullError`."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            for chunk in chunks:
                f.write(chunk)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        raise DiskFullError(f"{path}: cannot write ({exc.strerror or exc})") from None
    finally:
        tmp.unlink(missing_ok=True)


def write_tensor_file(path: Path, tensors: dict[str, Tensor], metadata: dict[str, str]) -> None:
    """Write ``tensors`` as a safetensors file with ``metadata`` in its header's
    ``__metadata__`` (atomically: temporary name, then rename)."""
    plain: dict[str, Tensor] = {}
    for name, t in tensors.items():
        if t.dtype not in _DTYPE_NAMES:
            raise CheckpointError(f"{name}: dtype {t.dtype} cannot be stored")
        # a private contiguous copy: safetensors refuses tensors that share storage
        plain[name] = t.detach().to("cpu").contiguous().clone()
    try:
        blob = safetensors.torch.save(plain, metadata={str(k): str(v) for k, v in metadata.items()})
    except (safetensors.SafetensorError, ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: cannot store the tensors ({exc})") from None
    _atomic_write(Path(path), [blob])


# What a file is, from its first bytes. A safetensors file starts with its header's length (8
# bytes, little endian) and then the header, a JSON object: byte 8 is ``{``. A ``torch.save``
# file is a zip archive (``PK\x03\x04``, or ``PK\x05\x06`` when empty); a raw pickle of protocol
# 2 or later starts with the PROTO opcode 0x80 and its protocol number. A safetensors header
# length can start with 0x80 too (a header of 128 + 256k bytes), so the first byte alone
# decides nothing: the layout is checked first, and only a file that does not hold it is
# looked at as a zip or a pickle.
_ZIP_MAGICS: Final = (b"PK\x03\x04", b"PK\x05\x06")
_PICKLE_PROTOCOLS: Final = range(2, 6)
_PREFIX_BYTES: Final = 9


def _has_tensor_layout(prefix: bytes, size: int) -> bool:
    """Whether a file of ``size`` bytes starting with ``prefix`` (at least 9 bytes of it) can
    be a safetensors file: a header length that fits the file and the format's limit, then
    ``{``."""
    if len(prefix) < _PREFIX_BYTES:
        return False
    (n,) = struct.unpack("<Q", prefix[:8])
    return 2 <= n <= min(_MAX_HEADER_BYTES, size - 8) and prefix[8:9] == b"{"


def _is_zip(prefix: bytes) -> bool:
    return prefix[:4] in _ZIP_MAGICS


def _is_pickle(prefix: bytes) -> bool:
    return len(prefix) >= 2 and prefix[0] == 0x80 and prefix[1] in _PICKLE_PROTOCOLS


def file_kind(prefix: bytes, size: int) -> str:
    """``safetensors``, ``zip`` (``torch.save``), ``pickle`` or ``foreign``, from a file's
    first 9 bytes and its size."""
    if _has_tensor_layout(prefix, size):
        return "safetensors"
    if _is_zip(prefix):
        return "zip"
    if _is_pickle(prefix):
        return "pickle"
    return "foreign"


def _refuse_foreign(path: Path, prefix: bytes, size: int) -> None:
    kind = file_kind(prefix, size)
    if kind == "zip":
        raise CheckpointError(
            f"{path}: is a torch.save (zip/pickle) file; refusing to unpickle it "
            "(vt-liquid checkpoints are plain tensor files)"
        )
    if kind == "pickle":
        raise CheckpointError(f"{path}: is a pickle; refusing to unpickle it")
    if kind == "foreign":
        if size < _PREFIX_BYTES:
            raise CheckpointError(f"{path}: {size} bytes, too short to be a checkpoint")
        (n,) = struct.unpack("<Q", prefix[:8])
        if n > min(_MAX_HEADER_BYTES, size - 8):
            raise CheckpointError(
                f"{path}: header length {n} exceeds the file ({size} bytes); not a checkpoint"
            )
        raise CheckpointError(
            f"{path}: not a tensor file (its {n}-byte header does not start with a JSON object)"
        )


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"key {key!r} appears twice")
        out[key] = value
    return out


def _no_constants(token: str) -> Any:
    raise ValueError(f"{token} is not JSON")


def _parse_header(path: Path, raw: bytes) -> tuple[dict[str, dict[str, Any]], dict[str, str]]:
    """The tensor entries and the metadata of a safetensors header, checked entry by entry."""
    try:
        header = json.loads(
            raw.decode("utf-8"), object_pairs_hook=_no_duplicates, parse_constant=_no_constants
        )
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise CheckpointError(f"{path}: unreadable header ({exc})") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{path}: unreadable header (not a JSON object)")
    metadata = header.pop("__metadata__", None)
    if metadata is None:
        metadata = {}
    if not isinstance(metadata, dict):
        raise CheckpointError(
            f"{path}: header __metadata__ is a {_json_type(metadata)}, not an object of strings"
        )
    bad = [k for k, v in metadata.items() if not isinstance(v, str)]
    if bad:
        raise CheckpointError(
            f"{path}: header __metadata__ value {bad[0]!r} is a "
            f"{_json_type(metadata[bad[0]])}, not a string"
        )
    entries: dict[str, dict[str, Any]] = {}
    for name, spec in header.items():
        entries[name] = _check_entry(path, name, spec)
    return entries, metadata


def _json_type(value: object) -> str:
    return {
        str: "string",
        list: "list",
        dict: "object",
        bool: "boolean",
        int: "number",
        float: "number",
        type(None): "null",
    }.get(type(value), type(value).__name__)


def _is_count(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _check_entry(path: Path, name: str, spec: object) -> dict[str, Any]:
    where = f"{path}: tensor {name!r}"
    if not isinstance(spec, dict):
        raise CheckpointError(f"{where} has a bad entry (a {_json_type(spec)}, not an object)")
    dtype, shape, offsets = spec.get("dtype"), spec.get("shape"), spec.get("data_offsets")
    if not isinstance(dtype, str) or dtype not in _DTYPES:
        raise CheckpointError(f"{where} has dtype {dtype!r}, not one of {', '.join(_DTYPES)}")
    if not isinstance(shape, list) or not all(_is_count(s) for s in shape):
        raise CheckpointError(f"{where} has shape {shape!r}, not a list of sizes >= 0")
    if (
        not isinstance(offsets, list)
        or len(offsets) != 2
        or not all(_is_count(o) for o in offsets)
        or offsets[0] > offsets[1]
    ):
        raise CheckpointError(
            f"{where} has data_offsets {offsets!r}, not [begin, end] with 0 <= begin <= end"
        )
    numel = math.prod(shape)
    itemsize = _ITEMSIZE[dtype]
    if offsets[1] - offsets[0] != numel * itemsize:
        raise CheckpointError(
            f"{where} byte range [{offsets[0]}, {offsets[1]}) is inconsistent with its "
            f"{dtype} shape {shape} ({numel * itemsize} bytes)"
        )
    return {"dtype": dtype, "shape": shape, "begin": offsets[0], "end": offsets[1]}


def _body_size(path: Path, entries: dict[str, dict[str, Any]]) -> int:
    """The data section's size the header implies: its byte ranges must tile it exactly."""
    end = 0
    for name, e in sorted(entries.items(), key=lambda kv: (kv[1]["begin"], kv[1]["end"])):
        if e["begin"] != end:
            what = "overlaps another" if e["begin"] < end else "leaves a gap before it"
            raise CheckpointError(
                f"{path}: tensor {name!r} byte range [{e['begin']}, {e['end']}) {what}; "
                "the header is inconsistent"
            )
        end = e["end"]
    return end


def read_tensor_file_with_metadata(path: Path) -> tuple[dict[str, Tensor], dict[str, str]]:
    """Read a safetensors file and its header's ``__metadata__``; never unpickles.

    Refuses anything but a regular file, and reads only what the header describes: its length
    (at most 64 MiB), then the data section its byte ranges cover, which must end the file.
    Raises :class:`CheckpointError` (one line) on anything odd.
    """
    path = Path(path)
    try:
        with open_regular(path, what="checkpoint") as (f, size):
            prefix = f.read(_PREFIX_BYTES)
            _refuse_foreign(path, prefix, size)
            (n,) = struct.unpack("<Q", prefix[:8])
            head = prefix[8:] + f.read(n - (len(prefix) - 8))
            entries, metadata = _parse_header(path, head)
            body = _body_size(path, entries)
            if 8 + n + body != size:
                raise CheckpointError(
                    f"{path}: header describes {8 + n + body} bytes, the file has {size}; "
                    "the file is inconsistent (cut short or padded)"
                )
            data = prefix[:8] + head + f.read(body)
    except FileReadError as exc:
        if exc.detail == "no such file":
            raise CheckpointError(f"{path}: no such checkpoint") from None
        raise CheckpointError(str(exc)) from None
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if len(data) != size:
        raise CheckpointError(f"{path}: the file changed while it was read")
    try:
        tensors = safetensors.torch.load(data)
    except Exception as exc:  # SafetensorError, or torch refusing a view
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{path}: not a readable tensor file ({first[:160]})") from None
    return tensors, metadata


def read_tensor_file(path: Path) -> dict[str, Tensor]:
    """A state dict from a safetensors file or a ``torch.save`` file of tensors.

    ``torch.save`` files are read with ``weights_only=True``: anything but tensors and plain
    containers is refused without being constructed.
    """
    path = Path(path)
    try:
        with open_regular(path, what="tensor file") as (f, size):
            prefix = f.read(_PREFIX_BYTES)
    except FileReadError as exc:
        raise CheckpointError(str(exc)) from None
    if file_kind(prefix, size) in ("zip", "pickle"):
        state = _torch_load_weights_only(path)
        if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
            raise CheckpointError(f"{path}: not a state dict of tensors")
        return {str(k): v for k, v in state.items()}
    return read_tensor_file_with_metadata(path)[0]


_MAX_TRAIN_STATE_BYTES: Final = 8 * 1024**3


def _torch_load_weights_only(path: Path) -> Any:
    """``torch.load(weights_only=True)`` of a regular file's bytes (read once, bounded)."""
    try:
        data = read_regular(path, limit=_MAX_TRAIN_STATE_BYTES, what="torch.save file")
    except FileReadError as exc:
        raise CheckpointError(str(exc)) from None
    try:
        return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # the restricted unpickler raises several types
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(
            f"{path}: refused (weights-only load failed: {first[:160]})"
        ) from None


# -- model checkpoints -------------------------------------------------------------------------

DIGEST_KEY: Final = "weights_sha256"
"""The ``__metadata__`` key of the weights' full sha256 (:func:`tensors_digest`)."""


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


def save_checkpoint(path: Path, model: VisuoTactileNet, info: ModelInfo) -> ModelInfo:
    """Write ``model`` and ``info`` to ``path``; returns the info with ``model_id`` filled in.

    The header's metadata holds the weights' full sha256 (``weights_sha256``); the model id
    carries its first 12 hex digits. Both are checked on load."""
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
    write_tensor_file(Path(path), tensors, metadata)
    return info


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
    """The checkpoint's :class:`ModelInfo` and its tensors, checked for format, version and the
    weights' digest."""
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
        raw = json.loads(meta["info"])
        if not isinstance(raw, dict):
            raise TypeError(f"info is a {_json_type(raw)}, not an object")
        info = ModelInfo.from_dict(raw)
    except (KeyError, ValueError, TypeError, AttributeError, RecursionError) as exc:
        raise CheckpointError(f"{path}: checkpoint info is unreadable ({exc})") from None
    if not isinstance(info.model_id, str) or not isinstance(info.variant, str):
        raise CheckpointError(f"{path}: checkpoint info is unreadable (model id or variant)")
    _verify_digest(Path(path), info, meta, tensors)
    return info, tensors


def load_checkpoint(
    path: Path, *, device: str | torch.device = "cpu"
) -> tuple[VisuoTactileNet, ModelInfo]:
    """Rebuild the model a checkpoint describes, in eval mode on ``device``.

    Raises :class:`CheckpointError` for a missing, foreign, pickled, other-version, damaged or
    inconsistent file.
    """
    info, tensors = read_info(Path(path))
    try:
        model = build_model(info.config)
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
            f"{_DTYPE_NAMES.get(tensors[k].dtype, tensors[k].dtype)}, the model's "
            f"{_DTYPE_NAMES.get(expected[k].dtype, expected[k].dtype)})"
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
    except OSError as exc:
        raise DiskFullError(f"{path}: cannot write ({exc.strerror or exc})") from None
    except RuntimeError as exc:  # torch.save's zip writer reports a failed write this way
        raise DiskFullError(f"{path}: cannot write ({str(exc).splitlines()[0][:160]})") from None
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
