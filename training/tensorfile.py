"""Tensor files that load without unpickling anything: the one safe reader and writer for
weights (model checkpoints, ImageNet weights) and the one reader of ``torch.save`` files.

A tensor file is a plain safetensors file, written and read with the ``safetensors`` package:
an 8-byte little-endian header length, a JSON header naming every tensor's dtype, shape and
byte range, then the raw tensor bytes; the header's ``__metadata__`` holds strings.

What a file is comes from what each format allows (:func:`file_kind`): a header length that
fits the file followed by a JSON object is a tensor file; a zip archive (``torch.save``) or a
pickle protocol mark is refused before anything is parsed. The header is checked entry by entry
(types, shapes, byte ranges tiling the data section exactly) and only the bytes it describes
are read: a damaged file is a one-line :class:`CheckpointError`. ``torch.save`` files (the
resumable training state, torchvision's weights) are read only with
``torch.load(weights_only=True)``, whose restricted unpickler refuses any object other than
tensors and plain containers without constructing it.
"""

from __future__ import annotations

import io
import json
import math
import os
import struct
from pathlib import Path
from typing import Any, Final

import safetensors
import safetensors.torch
import torch
from torch import Tensor

from schemas.errors import CheckpointError, DiskFullError
from schemas.files import FileReadError, open_regular, read_regular
from schemas.log import MCAP_MAGIC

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
DTYPE_NAMES: Final = {v: k for k, v in _DTYPES.items()}
_ITEMSIZE: Final = {k: torch.empty(0, dtype=v).element_size() for k, v in _DTYPES.items()}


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
        if t.dtype not in DTYPE_NAMES:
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
    """``safetensors``, ``zip`` (``torch.save``), ``pickle``, ``mcap`` (a trial log, passed
    where a checkpoint was wanted) or ``foreign``, from a file's first 9 bytes and its size."""
    if _has_tensor_layout(prefix, size):
        return "safetensors"
    if _is_zip(prefix):
        return "zip"
    if _is_pickle(prefix):
        return "pickle"
    if prefix.startswith(MCAP_MAGIC):
        return "mcap"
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
    if kind == "mcap":
        raise CheckpointError(
            f"{path}: is a trial log (MCAP), not a checkpoint; pass a model.ckpt from vt-train "
            "(RUN/<variant>/model.ckpt)"
        )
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
            f"{path}: header __metadata__ is a {json_type(metadata)}, not an object of strings"
        )
    bad = [k for k, v in metadata.items() if not isinstance(v, str)]
    if bad:
        raise CheckpointError(
            f"{path}: header __metadata__ value {bad[0]!r} is a "
            f"{json_type(metadata[bad[0]])}, not a string"
        )
    entries: dict[str, dict[str, Any]] = {}
    for name, spec in header.items():
        entries[name] = _check_entry(path, name, spec)
    return entries, metadata


def json_type(value: object) -> str:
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
        raise CheckpointError(f"{where} has a bad entry (a {json_type(spec)}, not an object)")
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
        state = torch_load_weights_only(path)
        if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
            raise CheckpointError(f"{path}: not a state dict of tensors")
        return {str(k): v for k, v in state.items()}
    return read_tensor_file_with_metadata(path)[0]


_MAX_TRAIN_STATE_BYTES: Final = 8 * 1024**3


def torch_load_weights_only(path: Path) -> Any:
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
