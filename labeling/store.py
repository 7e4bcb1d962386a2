"""Dataset files on disk: trial Parquet files with their footers, the manifest, atomic writes.

Every file is written under a hidden temporary name (``.<name>.tmp-<pid>-<n>``, which no
``*.parquet`` or ``*.json`` glob matches), fsynced, then renamed over its final name, so a crash
leaves either the old file or the new one. Leftover temporary files are removed by the next run.

Each trial file carries, in its Parquet key-value metadata under :data:`FOOTER_KEY`, the
manifest entry, the tactile statistics of its rows (raw and tared), the source log's sha256
and the config digest it was written with: an incremental run decides what to skip from footers alone.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import itertools
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Final

import pyarrow as pa
import pyarrow.parquet as pq

from labeling.contract import ARROW_SCHEMA, TrialEntry
from labeling.stats import ChannelStats
from schemas.errors import DiskFullError

FOOTER_KEY: Final = b"vt_liquid.label"
_TMP_MARK: Final = ".tmp-"
_counter = itertools.count()
_NO_DICTIONARY: Final = ("image_jpeg", "tactile_ut")
_NO_STATISTICS: Final = ("image_jpeg", "tactile_ut", "tactile_baseline_ut")
_PLAIN: Final = ("image_jpeg", "tactile_ut")
"""Stored uncompressed: JPEG does not compress, the tactile values' noise by 4 % only."""


def _leaf(field: pa.Field) -> str:
    """The Parquet column path of a field: a list's values are ``<name>.list.element``."""
    return (
        f"{field.name}.list.element"
        if pa.types.is_list(field.type) or pa.types.is_fixed_size_list(field.type)
        else field.name
    )


@dataclass(frozen=True, slots=True)
class Footer:
    entry: TrialEntry
    stats: ChannelStats
    """Of ``tactile_ut`` over the file's rows."""
    output_key: str
    tared_stats: ChannelStats = field(default_factory=ChannelStats.empty)
    """Of ``tactile_ut - tactile_baseline_ut`` over the rows (empty: no baseline)."""

    def to_json(self) -> str:
        entry = asdict(self.entry)
        entry.pop("source_log")
        body = {
            "entry": entry,
            "stats": self.stats.to_dict(),
            "tared_stats": self.tared_stats.to_dict(),
            "output_key": self.output_key,
        }
        return json.dumps(body, sort_keys=True)

    @classmethod
    def from_json(cls, text: str | bytes) -> Footer:
        raw = json.loads(text)
        entry = TrialEntry(source_log="", **raw["entry"])
        tared = raw.get("tared_stats")
        return cls(
            entry,
            ChannelStats.from_dict(raw["stats"]),
            str(raw["output_key"]),
            ChannelStats.empty() if tared is None else ChannelStats.from_dict(tared),
        )


def sha256_of(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def temp_path(final: Path) -> Path:
    return final.with_name(f".{final.name}{_TMP_MARK}{os.getpid()}-{next(_counter)}")


def remove_temp_files(folder: Path) -> int:
    """Remove temporary files a killed run left in ``folder``; returns how many."""
    removed = 0
    if not folder.is_dir():
        return 0
    for path in folder.iterdir():
        if path.name.startswith(".") and _TMP_MARK in path.name and path.is_file():
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
                removed += 1
    return removed


def fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_trial_temp(table: pa.Table, footer: Footer, final: Path, *, row_group_rows: int) -> Path:
    """Write a trial's table beside ``final`` under a temporary name; returns that name.

    JPEG bytes are stored uncompressed, without dictionary or statistics (they do not compress
    and nothing filters on them), the tactile values uncompressed without dictionary or
    statistics; the other columns (the baseline, constant per trial, included) are
    dictionary-encoded and zstd-compressed.
    """
    if not table.schema.equals(ARROW_SCHEMA):
        raise ValueError(f"trial table does not match the dataset schema:\n{table.schema}")
    table = table.replace_schema_metadata({FOOTER_KEY: footer.to_json().encode()})
    leaves = {f.name: _leaf(f) for f in table.schema}
    tmp = temp_path(final)
    try:
        with open(tmp, "xb") as f:
            pq.write_table(
                table,
                f,
                row_group_size=row_group_rows,
                compression={
                    leaf: ("NONE" if n in _PLAIN else "ZSTD") for n, leaf in leaves.items()
                },
                use_dictionary=[leaf for n, leaf in leaves.items() if n not in _NO_DICTIONARY],
                write_statistics=[leaf for n, leaf in leaves.items() if n not in _NO_STATISTICS],
            )
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        raise _write_error(tmp, final, exc) from None
    return tmp


def _write_error(tmp: Path, final: Path, exc: OSError) -> DiskFullError:
    with contextlib.suppress(OSError):
        tmp.unlink()
    reason = "disk full" if exc.errno == errno.ENOSPC else (exc.strerror or str(exc))
    return DiskFullError(f"{final}: cannot write ({reason}); the files written so far are kept")


def read_footer(path: Path) -> Footer | None:
    """The footer of a trial file, or None if it is not one of ours or does not read."""
    try:
        meta = pq.read_schema(path).metadata or {}
        text = meta.get(FOOTER_KEY)
        return Footer.from_json(text) if text is not None else None
    except (OSError, ValueError, TypeError, KeyError, pa.ArrowException):
        return None


def write_text_atomic(final: Path, text: str) -> None:
    tmp = temp_path(final)
    try:
        with open(tmp, "x", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
    except OSError as exc:
        raise _write_error(tmp, final, exc) from None
