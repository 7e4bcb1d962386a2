"""Opening a trial log: the one way to read a vt-liquid MCAP file, whole or cut short.

:func:`open_log` reads the file once, record by record, and keeps every message of every complete
chunk. It hides the mix of exceptions the mcap library raises on bad input (``struct.error``,
``EndOfFile``, CRC errors, decompression errors) behind our own types:

========================  =====================================================================
``EmptyLogError``         zero bytes
``ForeignLogError``       not MCAP (bad magic), or MCAP without the ``vt_liquid.trial`` record
``TruncatedLogError``     cut short: no footer, or a record running past the end of the file
``CorruptLogError``       a closed file (ends with the magic) whose bytes do not parse or whose
                          chunk checksum fails
``FormatVersionError``    written by a format major version this software does not read
``SchemaMismatchError``   a registered topic recorded with another schema
========================  =====================================================================

A truncated log raises unless ``allow_truncated=True``; then the returned log holds what the
complete chunks held and :attr:`TrialLog.truncation` says what was lost.
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from google.protobuf.message import DecodeError, Message
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

from schemas.errors import (
    CorruptLogError,
    EmptyLogError,
    ForeignLogError,
    FormatVersionError,
    LogError,
    SchemaMismatchError,
    TruncatedLogError,
)
from schemas.files import FileReadError, read_regular
from schemas.messages import MESSAGE_TYPES
from schemas.metadata import (
    OUTCOME_RECORD,
    RECOVERY_RECORD,
    TRIAL_RECORD,
    TrialMetadata,
    TrialOutcome,
)
from schemas.topics import FORMAT_MAJOR, PROFILE, TOPICS

MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass(frozen=True, slots=True)
class RawMessage:
    """A message as stored: channel topic, times, undecoded protobuf bytes."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes


@dataclass(frozen=True, slots=True)
class LogMessage:
    """A decoded message. ``message`` is an instance of the topic's registered class."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    message: Any


@dataclass(slots=True)
class TrialLog:
    """A trial log read into memory. Build with :func:`open_log`."""

    path: Path
    metadata: TrialMetadata
    outcome: TrialOutcome | None
    """None when the log has no outcome record: it was cut short or is still being written."""
    recovery: dict[str, str] | None
    channels: dict[str, str]
    """Topic -> schema name, for every channel in the log."""
    schemas: dict[str, bytes]
    """Schema name -> serialized FileDescriptorSet, as stored."""
    raw: list[RawMessage]
    """Every kept message, sorted by log time (stable: file order on ties)."""
    file_order_times: dict[str, list[int]]
    """Topic -> log times in the order they were written (for monotonicity checks)."""
    truncation: TruncatedLogError | None = None
    profile: str = ""
    file_size: int = 0
    metadata_records: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def status(self) -> str:
        """complete | interrupted | incomplete | recovered | truncated."""
        if self.truncation is not None:
            return "truncated"
        if self.recovery is not None:
            return "recovered"
        if self.outcome is None:
            return "truncated"
        return self.outcome.status

    def counts(self) -> dict[str, int]:
        """Messages kept per topic."""
        out: dict[str, int] = {}
        for m in self.raw:
            out[m.topic] = out.get(m.topic, 0) + 1
        return out

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
        """Decoded messages in log-time order, optionally only those on ``topics``.

        Raises :class:`CorruptLogError` for a payload that does not decode with its schema.
        """
        wanted = None if topics is None else set(topics)
        for raw in self.raw:
            if wanted is not None and raw.topic not in wanted:
                continue
            yield LogMessage(
                raw.topic, raw.log_time_ns, raw.publish_time_ns, raw.sequence, self.decode(raw)
            )

    def decode(self, raw: RawMessage) -> Message:
        cls = MESSAGE_TYPES.get(self.channels[raw.topic])
        if cls is None:
            raise CorruptLogError(self.path, f"no decoder for schema {self.channels[raw.topic]}")
        msg = cls()
        try:
            msg.ParseFromString(raw.data)
        except DecodeError:
            raise CorruptLogError(
                self.path, f"message on {raw.topic} at {raw.log_time_ns} ns does not decode"
            ) from None
        return msg

    @property
    def start_time_ns(self) -> int:
        return self.raw[0].log_time_ns if self.raw else self.metadata.start_time_ns

    @property
    def end_time_ns(self) -> int:
        return self.raw[-1].log_time_ns if self.raw else self.metadata.start_time_ns


@dataclass(slots=True)
class _Scan:
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    messages: list[McapMessage] = field(default_factory=list)
    footer: bool = False
    data_end: bool = False
    good_bytes: int = 0
    """File offset after the last record (or chunk) read completely."""
    error: str = ""


def _take(scan: _Scan, record: object) -> None:
    if isinstance(record, Header):
        scan.header = record
    elif isinstance(record, Schema):
        scan.schemas[record.id] = record
    elif isinstance(record, Channel):
        scan.channels[record.id] = record
    elif isinstance(record, McapMessage):
        scan.messages.append(record)
    elif isinstance(record, Metadata):
        scan.metadata.setdefault(record.name, dict(record.metadata))
    elif isinstance(record, DataEnd):
        scan.data_end = True
    elif isinstance(record, Footer):
        scan.footer = True


def _scan(data: bytes) -> _Scan:
    scan = _Scan()
    stream = io.BytesIO(data)
    reader = StreamReader(stream, emit_chunks=True, validate_crcs=True)
    try:
        for record in reader.records:
            if isinstance(record, Chunk):
                for inner in breakup_chunk(record, validate_crc=True):
                    _take(scan, inner)
            else:
                _take(scan, record)
            scan.good_bytes = stream.tell()
    except CRCValidationError as exc:
        scan.error = f"checksum mismatch ({exc})"
    except Exception as exc:
        # Bad input surfaces as McapError, struct.error, EOFError, ValueError, UnicodeDecodeError
        # or a zstd/lz4 error, depending on where the bytes stop making sense.
        scan.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return scan


def open_log(path: str | os.PathLike[str], *, allow_truncated: bool = False) -> TrialLog:
    """Open a trial log and read every message of its complete chunks.

    ``allow_truncated``: return a log cut short (``log.truncation`` describes the loss) instead
    of raising :class:`TruncatedLogError`. Corrupt, foreign and wrong-version files always raise.
    """
    path = Path(path)
    try:
        # a regular file only (not a FIFO, a device, a directory), read up to its size
        data = read_regular(path, what="trial log")
    except FileReadError as exc:
        raise LogError(path, exc.detail) from None
    return read_log(data, path=path, allow_truncated=allow_truncated)


def read_log(data: bytes, *, path: object = "<memory>", allow_truncated: bool = False) -> TrialLog:
    """:func:`open_log` over bytes already in memory (``path`` names them in errors)."""
    if not data:
        raise EmptyLogError(path, "empty file (0 bytes)")
    if len(data) < len(MCAP_MAGIC):
        if MCAP_MAGIC.startswith(data):
            raise TruncatedLogError(path, f"truncated inside the file magic ({len(data)} bytes)")
        raise ForeignLogError(path, f"not an MCAP file ({len(data)} bytes, starts {data[:8]!r})")
    if not data.startswith(MCAP_MAGIC):
        raise ForeignLogError(path, f"not an MCAP file (starts {data[:8]!r})")

    scan = _scan(data)
    closed = data.endswith(MCAP_MAGIC) and len(data) > 2 * len(MCAP_MAGIC)
    if scan.error and closed:
        raise CorruptLogError(path, f"damaged at byte ~{scan.good_bytes}: {scan.error}")

    trial_record = scan.metadata.get(TRIAL_RECORD)
    if trial_record is None:
        other_profile = scan.header is not None and scan.header.profile not in ("", PROFILE)
        if other_profile or scan.footer or scan.messages:
            names = sorted({s.name for s in scan.schemas.values()})
            shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
            raise ForeignLogError(
                path,
                f"MCAP file but not a vt-liquid trial log (no {TRIAL_RECORD} metadata; "
                f"profile {scan.header.profile if scan.header else ''!r}; schemas: {shown or 'none'})",
            )
        raise TruncatedLogError(
            path, f"truncated after the header ({len(data)} bytes, no trial metadata, 0 messages)"
        )
    try:
        metadata = TrialMetadata.from_record(trial_record)
    except (ValueError, TypeError) as exc:
        raise CorruptLogError(path, f"unreadable {TRIAL_RECORD} record ({exc})") from None
    try:
        major = int(metadata.format_version.split(".")[0])
    except ValueError:
        raise FormatVersionError(
            path, f"format version {metadata.format_version!r} is not major.minor"
        ) from None
    if major != FORMAT_MAJOR:
        raise FormatVersionError(
            path,
            f"format version {metadata.format_version}; this software reads {FORMAT_MAJOR}.x",
        )

    channels: dict[int, tuple[str, str]] = {}
    for cid, channel in scan.channels.items():
        schema = scan.schemas.get(channel.schema_id)
        schema_name = schema.name if schema else ""
        registered = TOPICS.get(channel.topic)
        if registered is not None and registered.schema != schema_name:
            raise SchemaMismatchError(
                path,
                f"topic {channel.topic} recorded as {schema_name or 'no schema'}, "
                f"the registry says {registered.schema}",
            )
        channels[cid] = (channel.topic, schema_name)

    file_order: dict[str, list[int]] = {}
    raw: list[RawMessage] = []
    for m in scan.messages:
        if m.channel_id not in channels:
            raise CorruptLogError(path, f"message on unknown channel {m.channel_id}")
        topic = channels[m.channel_id][0]
        file_order.setdefault(topic, []).append(m.log_time)
        raw.append(RawMessage(topic, m.log_time, m.publish_time, m.sequence, m.data))
    raw.sort(key=lambda r: r.log_time_ns)

    truncation = None
    if scan.error or not scan.footer:
        kept = len(raw)
        trailing = len(data) - scan.good_bytes
        # The unreadable tail is the chunk being written: estimate what it held from the mean
        # stored size of the messages kept.
        mean_size = sum(len(r.data) for r in raw) / kept if kept else 0
        lost = round(trailing / mean_size) if mean_size else 0
        estimated = kept + lost if lost else None
        span_s = (raw[-1].log_time_ns - raw[0].log_time_ns) / 1e9 if raw else 0.0
        detail = (
            f"truncated after {kept} of ~{estimated} messages"
            if estimated
            else (f"truncated after {kept} messages")
        )
        detail += f" ({span_s:.1f} s kept; {trailing} trailing bytes unreadable, no summary)"
        truncation = TruncatedLogError(
            path,
            detail,
            messages_kept=kept,
            messages_estimated=estimated,
            bytes_unreadable=trailing,
        )
        if not allow_truncated:
            raise truncation

    outcome_record = scan.metadata.get(OUTCOME_RECORD)
    outcome = None
    if outcome_record is not None:
        try:
            outcome = TrialOutcome.from_record(outcome_record)
        except (ValueError, TypeError) as exc:
            raise CorruptLogError(path, f"unreadable {OUTCOME_RECORD} record ({exc})") from None
    return TrialLog(
        path=Path(str(path)),
        metadata=metadata,
        outcome=outcome,
        recovery=scan.metadata.get(RECOVERY_RECORD),
        channels={topic: schema for topic, schema in channels.values()},
        schemas={s.name: s.data for s in scan.schemas.values()},
        raw=raw,
        file_order_times=file_order,
        truncation=truncation,
        profile=scan.header.profile if scan.header else "",
        file_size=len(data),
        metadata_records=scan.metadata,
    )
