"""JSON records written atomically: under a temporary name, then renamed, so a failed write (a
full disk) leaves the file as it was and no temporary behind. NaN and infinities are written
as null, so every record stays valid JSON."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any


def write_json(path: Path, obj: Any) -> None:
    """``obj`` as indented JSON with sorted keys (:func:`finite` first; paths as strings)."""
    text = json.dumps(finite(obj), indent=2, sort_keys=True, allow_nan=False, default=_path_text)
    write_text(path, text + "\n")


def _path_text(value: Any) -> str:
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} {value!r} is not JSON")


def write_text(path: Path, text: str) -> None:
    """Write under a temporary name, then rename: a failed write (a full disk) leaves the file
    as it was, and no temporary behind."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as exc:  # a failed write names no file: name the one it was for
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    finally:
        tmp.unlink(missing_ok=True)


def finite(obj: Any) -> Any:
    """NaN and infinities -> None, recursively, so records stay valid JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    return obj
