"""The stored JPEGs of a dataset, read from its Parquet files on demand.

:class:`ImageStore` is a read-only sequence of a dataset's ``image_jpeg`` values (bytes, or None
for a row without an image) that holds an index, not the images: per row its file, byte
offset and length, 16 bytes a row. The labeler stores ``image_jpeg`` uncompressed and
PLAIN-encoded (labeling/store.py), so each JPEG lies in its file as it is: a read is one
``os.pread`` of its bytes (the operating system's page cache, not this process, holds what
was read recently, so the process's memory does not grow with the dataset). Offsets are found
once, when the dataset is loaded, by reading each trial's image column (one trial at a time)
and locating every value in its column chunk; each is checked byte for byte.

A file whose image column is laid out otherwise (compressed, dictionary-encoded: not one the
labeler wrote) is read through pyarrow instead, a whole row group at a time, keeping the last
:data:`CACHED_ROW_GROUPS` row groups read: slower, the same bytes.
"""

from __future__ import annotations

import os
import struct
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final, SupportsIndex, overload

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from schemas.errors import DatasetError

COLUMN: Final = "image_jpeg"
NO_IMAGE: Final = -1
"""The length of a row without an image."""
IN_ROW_GROUP: Final = -2
"""The length of a row read through pyarrow (its offset: the row within its file)."""
CACHED_ROW_GROUPS: Final = 8


@dataclass(frozen=True, slots=True)
class _Located:
    offsets: np.ndarray
    lengths: np.ndarray


def _locate(path: Path, table_column: pa.ChunkedArray, meta: pq.FileMetaData) -> _Located | None:
    """The byte offset and length in ``path`` of each value of its image column, or None when
    the column is not stored uncompressed and PLAIN (then it is read through pyarrow)."""
    values = table_column.to_pylist()
    offsets = np.full(len(values), 0, np.int64)
    lengths = np.full(len(values), NO_IMAGE, np.int32)
    column = meta.schema.names.index(COLUMN) if COLUMN in meta.schema.names else -1
    if column < 0:
        return None
    row = 0
    with open(path, "rb") as f:
        for g in range(meta.num_row_groups):
            chunk = meta.row_group(g).column(column)
            if chunk.compression != "UNCOMPRESSED" or chunk.has_dictionary_page:
                return None
            start = chunk.data_page_offset
            f.seek(start)
            region = f.read(chunk.total_compressed_size)
            pos = 0
            for i in range(row, row + meta.row_group(g).num_rows):
                value = values[i]
                if value is None:
                    continue
                key = struct.pack("<i", len(value)) + value[:64]
                hit = region.find(key, pos)
                if hit < 0 or region[hit + 4 : hit + 4 + len(value)] != value:
                    return None
                offsets[i], lengths[i] = start + hit + 4, len(value)
                pos = hit + 4 + len(value)
            row += meta.row_group(g).num_rows
    return _Located(offsets, lengths)


class ImageStore(Sequence[bytes]):
    """A dataset's JPEGs by row, read from the trial files on demand (see the module).

    A row without an image (a trial recorded without a camera) reads as None. The items are
    typed ``bytes``, as the list this replaces was: code that may meet such rows checks the
    manifest's ``has_images`` or goes through :func:`training.data.stored_image`."""

    def __init__(
        self,
        files: Sequence[Path],
        file_index: np.ndarray,
        offsets: np.ndarray,
        lengths: np.ndarray,
        *,
        memory: list[bytes | None] | None = None,
        stamps: Sequence[tuple[int, int]] | None = None,
    ) -> None:
        self.files = [Path(p) for p in files]
        self.file_index = np.asarray(file_index, np.int32)
        """(N,) which of :attr:`files` holds each row."""
        self.offsets = np.asarray(offsets, np.int64)
        """(N,) the byte offset of each JPEG in its file (a row read through pyarrow: its row
        in the file)."""
        self.lengths = np.asarray(lengths, np.int32)
        """(N,) each JPEG's length in bytes, :data:`NO_IMAGE` or :data:`IN_ROW_GROUP`."""
        self._memory = memory
        self.stamps = [_stamp(p) for p in self.files] if stamps is None else list(stamps)
        """Each file's (size, mtime_ns) when loaded: a file changed since is refused."""
        self._groups: OrderedDict[tuple[int, int], list[bytes | None]] = OrderedDict()

    @classmethod
    def of_trial(cls, path: Path, table_column: pa.ChunkedArray) -> ImageStore:
        """The images of one trial file, whose ``image_jpeg`` column was read (transiently) as
        ``table_column``."""
        try:
            meta = pq.read_metadata(path)
        except (pa.ArrowInvalid, OSError) as exc:
            raise DatasetError(f"{path}: unreadable ({exc})") from None
        n = len(table_column)
        located = _locate(path, table_column, meta)
        if located is None:
            nulls = np.asarray(table_column.is_null().to_numpy(zero_copy_only=False), bool)
            lengths = np.where(nulls, NO_IMAGE, IN_ROW_GROUP).astype(np.int32)
            located = _Located(np.arange(n, dtype=np.int64), lengths)
        return cls([path], np.zeros(n, np.int32), located.offsets, located.lengths)

    @classmethod
    def in_memory(cls, values: Sequence[bytes | None]) -> ImageStore:
        """A store over bytes already in memory (tests, images from elsewhere)."""
        empty = np.zeros(0, np.int64)
        return cls([], empty, empty, empty, memory=list(values))

    @staticmethod
    def concat(parts: Sequence[ImageStore]) -> ImageStore:
        if any(p._memory is not None for p in parts):
            return ImageStore.in_memory([b for p in parts for b in p])
        files: list[Path] = []
        stamps: list[tuple[int, int]] = []
        index = []
        for p in parts:
            index.append(p.file_index + len(files))
            files.extend(p.files)
            stamps.extend(p.stamps)
        return ImageStore(
            files,
            np.concatenate(index) if index else np.zeros(0, np.int32),
            np.concatenate([p.offsets for p in parts]) if parts else np.zeros(0, np.int64),
            np.concatenate([p.lengths for p in parts]) if parts else np.zeros(0, np.int32),
            stamps=stamps,
        )

    def __len__(self) -> int:
        return len(self._memory) if self._memory is not None else len(self.lengths)

    @overload
    def __getitem__(self, i: SupportsIndex) -> bytes: ...
    @overload
    def __getitem__(self, i: slice) -> list[bytes]: ...
    def __getitem__(self, i: SupportsIndex | slice) -> bytes | list[bytes]:
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        if self._memory is not None:
            return self._memory[i]  # type: ignore[return-value]
        row = i.__index__()
        if row < 0:
            row += len(self)
        if not 0 <= row < len(self):
            raise IndexError(f"image {i} of {len(self)}")
        length = int(self.lengths[row])
        if length == NO_IMAGE:
            return None  # type: ignore[return-value]
        path = self.files[int(self.file_index[row])]
        if length == IN_ROW_GROUP:
            return self._from_row_group(int(self.file_index[row]), int(self.offsets[row]))  # type: ignore[return-value]
        file = int(self.file_index[row])
        try:
            fd = os.open(path, os.O_RDONLY)
            try:
                st = os.fstat(fd)
                data = os.pread(fd, length, int(self.offsets[row]))
            finally:
                os.close(fd)
        except OSError as exc:
            raise DatasetError(f"{path}: cannot read an image ({exc.strerror or exc})") from None
        if (st.st_size, st.st_mtime_ns) != self.stamps[file] or len(data) != length:
            raise DatasetError(f"{path}: changed since the dataset was loaded; load it again")
        return data

    def __iter__(self) -> Iterator[bytes]:
        return (self[i] for i in range(len(self)))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Sequence):
            return NotImplemented
        return len(self) == len(other) and all(a == b for a, b in zip(self, other, strict=True))

    __hash__ = None  # type: ignore[assignment]

    def __reduce__(self) -> tuple[object, ...]:
        # a worker process gets the index, not the cache of row groups
        args = (self.files, self.file_index, self.offsets, self.lengths)
        return (_rebuild, (*args, self._memory, self.stamps))

    def _from_row_group(self, file: int, row_in_file: int) -> bytes | None:
        path = self.files[file]
        try:
            pf = pq.ParquetFile(path)
            group, first = 0, 0
            while first + pf.metadata.row_group(group).num_rows <= row_in_file:
                first += pf.metadata.row_group(group).num_rows
                group += 1
            key = (file, group)
            values = self._groups.get(key)
            if values is None:
                values = pf.read_row_group(group, columns=[COLUMN]).column(0).to_pylist()
                self._groups[key] = values
                while len(self._groups) > CACHED_ROW_GROUPS:
                    self._groups.popitem(last=False)
            else:
                self._groups.move_to_end(key)
        except (pa.ArrowInvalid, OSError, IndexError) as exc:
            raise DatasetError(f"{path}: cannot read an image ({exc})") from None
        return values[row_in_file - first]


def _stamp(path: Path) -> tuple[int, int]:
    try:
        st = os.stat(path)
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    return st.st_size, st.st_mtime_ns


def _rebuild(
    files: list[Path],
    file_index: np.ndarray,
    offsets: np.ndarray,
    lengths: np.ndarray,
    memory: list[bytes | None] | None,
    stamps: list[tuple[int, int]],
) -> ImageStore:
    return ImageStore(files, file_index, offsets, lengths, memory=memory, stamps=stamps)
