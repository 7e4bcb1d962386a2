"""The crash-safe trial writer: one MCAP file per trial.

Guarantees (see docs/format.md, "Crash safety"):

- The file is created exclusively (``O_CREAT | O_EXCL``) under a temporary name,
  ``.<name>.partial`` beside the final one, and linked to the final name only when the trial
  closes; neither an existing trial nor an existing partial file is ever truncated or replaced.
- Schemas, channels and the ``vt_liquid.trial`` metadata record are written and fsynced before the
  first message, so any file that holds data also describes itself.
- The open chunk is closed, flushed and fsynced whenever ``flush_interval_s`` has passed in wall
  time or in log time since the last flush: a ``kill -9`` or a power loss loses at most that
  interval. ``vt-recover`` rebuilds the summary of such a file.
- Chunks are uncompressed: JPEG payloads do not compress (ratio 1.00 measured) and zstd would
  cost 2.3x the write CPU for nothing.

Not thread-safe: one writer thread owns it.
"""

from __future__ import annotations

import contextlib
import errno
import os
import time
from collections.abc import Iterable
from pathlib import Path
from types import TracebackType
from typing import IO

from google.protobuf.message import Message
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType, IndexType, Writer
from mcap_protobuf.schema import register_schema

from schemas.cli_exit import sigint_held
from schemas.errors import DiskFullError, OutputExistsError, VtError
from schemas.messages import MESSAGE_TYPES
from schemas.metadata import OUTCOME_RECORD, TRIAL_RECORD, TrialMetadata, TrialOutcome
from schemas.topics import PROFILE, TOPICS

DEFAULT_FLUSH_INTERVAL_S = 0.25
_CHUNK_SIZE = 4 * 1024 * 1024  # upper bound; the flush interval closes chunks long before


def partial_path(final: Path) -> Path:
    """Where a trial is written until it closes."""
    return final.with_name(f".{final.name}.partial")


class TrialWriter:
    """Writes one trial log. Use as a context manager or call :meth:`close` / :meth:`abandon`.

    ``topics``: the registered topics this trial may write; their channels are registered up
    front. ``flush_interval_s``: the most data (wall or log time) a crash may lose.
    ``fsync``: turn off only for throwaway output (tests of other parts, benchmarks of the bare
    writer path).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        metadata: TrialMetadata,
        *,
        topics: Iterable[str] = tuple(TOPICS),
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        fsync: bool = True,
    ) -> None:
        if flush_interval_s <= 0:
            raise VtError(f"flush interval must be positive, got {flush_interval_s} s")
        self.path = Path(path)
        self.partial = partial_path(self.path)
        if self.path.exists():
            raise OutputExistsError(self.path, "trial logs are never overwritten")
        self._flush_interval_ns = int(flush_interval_s * 1e9)
        self._fsync = fsync
        self._closed = False
        self.counts: dict[str, int] = {}
        self._sequences: dict[str, int] = {}
        try:
            fd = os.open(self.partial, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            raise OutputExistsError(
                self.partial, "a partial trial log is in the way (vt-recover it or move it)"
            ) from None
        except OSError as exc:
            raise self._write_error(exc) from None
        self._file: IO[bytes] = os.fdopen(fd, "wb", buffering=1024 * 1024)
        self._writer = Writer(
            self._file,
            chunk_size=_CHUNK_SIZE,
            compression=CompressionType.NONE,
            index_types=IndexType.ALL,
        )
        self._channels: dict[str, int] = {}
        try:
            self._writer.start(profile=PROFILE, library="vt-liquid")
            for topic in topics:
                self._register(topic)
            self._writer.add_metadata(TRIAL_RECORD, metadata.to_record())
            self._sync()
        except OSError as exc:
            raise self._write_error(exc) from None
        self._last_flush_wall_ns = time.monotonic_ns()
        self._last_flush_log_ns: int | None = None
        self._last_message_log_ns: int | None = None

    def _register(self, topic: str) -> int:
        registered = TOPICS.get(topic)
        if registered is None:
            raise VtError(f"topic {topic} is not in the topic registry (schemas.topics)")
        schema_id = register_schema(self._writer, MESSAGE_TYPES[registered.schema])
        cid = self._writer.register_channel(
            topic=topic, message_encoding=MessageEncoding.Protobuf, schema_id=schema_id
        )
        self._channels[topic] = cid
        return cid

    def _write_error(self, exc: OSError) -> VtError:
        if exc.errno == errno.ENOSPC:
            return DiskFullError(f"{self.partial}: disk full; the trial so far is kept there")
        return DiskFullError(f"{self.partial}: write failed ({exc.strerror or exc})")

    def _sync(self) -> None:
        self._writer.flush()
        self._file.flush()
        if self._fsync:
            os.fsync(self._file.fileno())

    def flush(self) -> None:
        """Close the open chunk, flush and fsync now (the writer thread calls this when its
        queue has been idle for a flush interval, so a stalled stream still loses at most that)."""
        if self._closed:
            return
        try:
            self._sync()
        except OSError as exc:
            raise self._write_error(exc) from None
        self._last_flush_wall_ns = time.monotonic_ns()
        if self._last_message_log_ns is not None:
            self._last_flush_log_ns = self._last_message_log_ns

    def write(
        self,
        topic: str,
        message: Message,
        *,
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> None:
        """Append one message. Raises :class:`DiskFullError` if the bytes cannot be written."""
        if self._closed:
            raise VtError(f"{self.path}: write after close")
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._register(topic)
        seq = self._sequences.get(topic, 0)
        self._sequences[topic] = seq + 1
        try:
            self._writer.add_message(
                channel_id=cid,
                log_time=log_time_ns,
                data=message.SerializeToString(),
                publish_time=log_time_ns if publish_time_ns is None else publish_time_ns,
                sequence=seq,
            )
            self.counts[topic] = self.counts.get(topic, 0) + 1
            self._last_message_log_ns = log_time_ns
            if self._last_flush_log_ns is None:
                self._last_flush_log_ns = log_time_ns
            now = time.monotonic_ns()
            if (
                now - self._last_flush_wall_ns >= self._flush_interval_ns
                or log_time_ns - self._last_flush_log_ns >= self._flush_interval_ns
            ):
                self._sync()
                self._last_flush_wall_ns = now
                self._last_flush_log_ns = log_time_ns
        except OSError as exc:
            raise self._write_error(exc) from None

    def close(self, outcome: TrialOutcome | None = None) -> Path:
        """Write the outcome record and the summary, fsync, and move to the final name."""
        if self._closed:
            return self.path
        outcome = outcome or TrialOutcome()
        if not outcome.counts:
            outcome.counts = dict(self.counts)
        try:
            self._writer.add_metadata(OUTCOME_RECORD, outcome.to_record())
            self._writer.finish()
            self._file.flush()
            if self._fsync:
                os.fsync(self._file.fileno())
            self._file.close()
        except OSError as exc:
            self._closed = True
            raise self._write_error(exc) from None
        self._closed = True
        publish_no_clobber(self.partial, self.path, fsync=self._fsync)
        return self.path

    def abandon(self) -> Path:
        """Stop writing without a summary (after a write error): the partial file stays for
        ``vt-recover``. Returns its path."""
        if not self._closed:
            self._closed = True
            # The bytes that reached the disk are what vt-recover will read.
            with contextlib.suppress(OSError):
                self._file.close()
        return self.partial

    def __enter__(self) -> TrialWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abandon()


def publish_no_clobber(src: Path, dst: Path, *, fsync: bool) -> None:
    """Give ``src`` the name ``dst`` atomically, failing rather than replacing ``dst``; a
    Ctrl-C in between waits until it has its one name (:func:`schemas.cli_exit.sigint_held`)."""
    with sigint_held():
        try:
            os.link(src, dst)
        except FileExistsError:
            raise OutputExistsError(dst, f"the finished trial stays at {src}") from None
        os.unlink(src)
    if fsync:
        dir_fd = os.open(dst.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
