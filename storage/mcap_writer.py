"""Writing one session's MCAP file: chunked, compressed, indexed, schemas embedded, small crash window.

:class:`SessionWriter` lays out the file itself and serialises every record but one with the
official Python library's record classes (``mcap.records``); it writes the one record a recorder
writes thousands of times a second, the *Message* inside a chunk, and its *Message Index* with
``struct`` and ``array`` straight into the chunk buffer.  The library's ``Writer.add_message``
builds a dataclass, a dict entry and eight small writes per message (4-6 us here, more than half of
the recorder's time, ``benchmarks/bench_recorder.py``); appending one packed 31-byte prefix and the
payload to a ``bytearray`` costs well under a microsecond.  The library's writer also keeps one
``ChunkIndex`` object (with a dict per chunk) for the whole file, about 1.5 kB per chunk, which
grew the recorder by ~6 MB an hour in the soak; here each chunk's index is kept as its serialised
bytes (~150 B).  The layout (data section, summary with repeated schemas and channels, statistics,
chunk, attachment and metadata indexes, summary offsets, footer, CRCs everywhere) is the one the
library's writer produces, and every file is read back in the tests by the library's reader with
CRC validation and by the TypeScript ``@mcap/core``.  What a recorder needs on top:

* **Chunks by time as well as size.**  We close a chunk when it is ``chunk_interval_s`` old or
  ``chunk_bytes`` large, whichever comes first, and flush it to the kernel at once, so a recorder
  killed with SIGKILL loses at most the chunk in progress (about a second) and everything before it
  is recoverable (:mod:`storage.recover`).  Schemas and channels are written in the data section
  when first used, ahead of any chunk that refers to them.
* **One schema per message type, embedded** (``protobuf``: the ``FileDescriptorSet`` of
  ``neurogaze.v1``), one channel per stream, so Foxglove and the official readers decode every
  message and plot fields by path (``/eeg/raw.data_uv[3]``).
* **Never overwrite**: the file is created with ``O_EXCL``.
* **Clear errors**: a full disk, a vanished folder or a read-only file system raises
  :class:`LakeWriteError` naming the file and the errno, and the writer refuses further writes, so
  the caller can stop the session rather than drop data silently.
* Optional ``fsync`` after each chunk (on by default: a power cut then also loses at most a chunk).
"""

from __future__ import annotations

import errno
import fcntl
import io
import os
import struct
import sys
import threading
import time
import zlib
from array import array
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    McapRecord,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import __version__ as MCAP_VERSION

import shared
from shared import messages
from storage.lake import LakeError
from storage.session_log import AttachmentRecord, MetaRecord

__all__ = [
    "COMPRESSIONS",
    "LakeWriteError",
    "SessionWriter",
    "library_string",
]

COMPRESSIONS: tuple[str, ...] = ("zstd", "lz4", "none")

_MAGIC = b"\x89MCAP0\r\n"
# A Message record's prefix: opcode, record length, channel id, sequence, log time, publish time.
_MESSAGE = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS = 2 + 4 + 8 + 8
# A Message Index record's prefix: opcode, record length, channel id, byte length of its pairs.
_MESSAGE_INDEX = struct.Struct("<BQHI")
_FOOTER_PREFIX = struct.Struct("<BQQQ")
# The index pairs are written as the machine's unsigned 64-bit integers; MCAP is little-endian.
_SWAP = sys.byteorder != "little"
assert array("Q").itemsize == 8


def library_string() -> str:
    """The MCAP header's ``library`` field: who wrote the file."""
    return f"neurogaze {shared.__version__}; mcap-python {MCAP_VERSION}"


def _compressor(name: str) -> Callable[[bytes], bytes]:
    if name == "zstd":
        import zstandard

        return zstandard.ZstdCompressor().compress
    if name == "lz4":
        import lz4.frame

        return lz4.frame.compress
    return bytes


class LakeWriteError(LakeError):
    """A session file could not be written (disk full, unwritable, gone); the file is left as it was.

    Attributes
    ----------
    path : Path
        The file.
    errno : int or None
        The operating system's error number (``errno.ENOSPC`` for a full disk).
    """

    def __init__(self, path: Path, action: str, exc: OSError) -> None:
        self.path = path
        self.errno = exc.errno
        name = errno.errorcode.get(exc.errno or 0, "")
        why = exc.strerror or str(exc)
        hint = "; free space, then run `neurogaze lake recover`" if exc.errno in (errno.ENOSPC, errno.EDQUOT) else ""
        super().__init__(f"cannot {action} {path}: {why}{f' ({name})' if name else ''}{hint}")



class SessionWriter:
    """One MCAP file being written.

    Parameters
    ----------
    path
        The file to create (it must not exist).
    compression
        ``"zstd"`` (default), ``"lz4"`` or ``"none"``.
    chunk_bytes
        Close a chunk once its uncompressed records reach this size.
    chunk_interval_s
        Close a chunk once its first message is this old (checked by :meth:`close_chunk_if_due`,
        which the recorder calls on every message and from a timer).
    fsync
        ``os.fsync`` after each chunk (and at the end).
    stream
        Write to this binary stream instead of creating ``path`` (tests use ``/dev/full``).
    clock
        Monotonic clock in seconds (injectable for tests).

    Raises
    ------
    LakeWriteError
        If the file cannot be created or its header written.

    Notes
    -----
    Thread-safe: the recorder's receiving thread writes while its timer closes chunks.  Memory is
    the open chunk (its records and one ``array`` of index pairs per channel) plus ~150 bytes per
    closed chunk for the summary's chunk index (all of them in one ``bytearray``).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        compression: str = "zstd",
        chunk_bytes: int = 4 << 20,
        chunk_interval_s: float = 1.0,
        fsync: bool = True,
        stream: IO[bytes] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if compression not in COMPRESSIONS:
            raise LakeError(f"compression must be one of {', '.join(COMPRESSIONS)}, got {compression!r}")
        if chunk_bytes < 1024:
            raise LakeError(f"chunk_bytes must be at least 1024, got {chunk_bytes}")
        if not chunk_interval_s > 0:
            raise LakeError(f"chunk_interval_s must be positive, got {chunk_interval_s}")
        self.path = Path(path)
        self.compression = compression
        self.chunk_bytes = int(chunk_bytes)
        self.chunk_interval_s = float(chunk_interval_s)
        self.fsync = fsync
        self._clock = clock
        self._compress = _compressor(compression)
        self._lock = threading.Lock()
        # What the summary repeats, and its indexes.
        self._schemas: dict[str, Schema] = {}
        self._channels: dict[str, Channel] = {}
        self._channel_records: list[Channel] = []
        self._chunk_indexes = bytearray()  # the serialised ChunkIndex records, ~150 B each
        self._chunk_count = 0
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._channel_counts: dict[int, int] = {}
        self._start_time: int | None = None
        self._end_time = 0
        # The open chunk: its records, and per channel the (log time, offset) pairs of its messages.
        self._chunk = bytearray()
        self._pairs: dict[int, array[int]] = {}
        self._chunk_started: float | None = None
        self._offset = 0  # bytes handed to the stream so far
        self._crc = 0  # CRC-32 of the data section so far
        self.messages = 0
        self.chunks = 0
        self.failed: LakeWriteError | None = None
        self.finished = False
        if stream is None:
            try:
                fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            except OSError as exc:
                raise LakeWriteError(self.path, "create", exc) from None
            # An advisory lock for as long as we write: `lake recover` refuses a file a live recorder
            # holds; the kernel drops the lock when the process dies, even by SIGKILL.
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                pass  # file systems without flock (some network mounts): recording matters more
            self._stream: IO[bytes] = os.fdopen(fd, "wb")
            self._owns_stream = True
        else:
            self._stream = io.BufferedWriter(stream) if isinstance(stream, io.RawIOBase) else stream
            self._owns_stream = False
        self._guard("write the header of", lambda: (self._emit(_MAGIC),
                                                     self._emit(_serialise(Header("", library_string()))),
                                                     self._stream.flush()))

    # --- errors and output --------------------------------------------------------------------------

    def _guard(self, action: str, fn: Callable[[], Any]) -> Any:
        if self.failed is not None:
            raise self.failed
        if self.finished:
            raise LakeError(f"{self.path} is already finished; cannot {action} it")
        try:
            return fn()
        except OSError as exc:
            self.failed = LakeWriteError(self.path, action, exc)
            raise self.failed from None

    def _emit(self, data: bytes | bytearray, *, data_section: bool = True) -> int:
        """Write ``data`` to the stream; returns the offset it starts at."""
        at = self._offset
        self._stream.write(data)
        self._offset += len(data)
        if data_section:
            self._crc = zlib.crc32(data, self._crc)
        return at

    # --- channels -----------------------------------------------------------------------------------

    def channel(self, topic: str, kind: Any, metadata: dict[str, str] | None = None) -> int:
        """The channel id of ``topic`` (registered, with its type's schema, on first use)."""
        existing = self._channels.get(topic)
        if existing is not None:
            return existing.id
        full_name = messages.full_name(kind)
        with self._lock:
            schema = self._schemas.get(full_name)
            if schema is None:
                schema = Schema(id=len(self._schemas) + 1, name=full_name, encoding="protobuf",
                                data=messages.file_descriptor_set())
                self._guard("write a schema to", lambda: (self._emit(_serialise(schema)), self._stream.flush()))
                self._schemas[full_name] = schema
            channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding="protobuf",
                              metadata=dict(metadata or {}), schema_id=schema.id)
            self._guard("write a channel to", lambda: (self._emit(_serialise(channel)), self._stream.flush()))
            self._channels[topic] = channel
            self._channel_records.append(channel)
            self._channel_counts[channel.id] = 0
        return channel.id

    # --- records ------------------------------------------------------------------------------------

    def write(self, channel_id: int, payload: bytes, *, log_time_ns: int, publish_time_ns: int, sequence: int) -> None:
        """Add one message (its payload as it came off the bus) to the open chunk.

        The open chunk is in memory (it reaches the file when it closes), so this does no I/O unless
        the chunk reaches ``chunk_bytes``.
        """
        with self._lock:
            if self.failed is not None or self.finished:
                self._guard("write a message to", _nothing)  # raises the error or says it is finished
            chunk = self._chunk
            pairs = self._pairs.get(channel_id)
            if pairs is None:
                if channel_id not in self._channel_counts:
                    raise LakeError(f"channel {channel_id} of {self.path} was never registered")
                pairs = self._pairs[channel_id] = array("Q")
                if self._chunk_started is None:
                    self._chunk_started = self._clock()
            pairs.append(log_time_ns)
            pairs.append(len(chunk))
            chunk += _MESSAGE.pack(Opcode.MESSAGE, _MESSAGE_FIELDS + len(payload), channel_id,
                                   sequence & 0xFFFFFFFF, log_time_ns, publish_time_ns)
            chunk += payload
            self.messages += 1
            if len(chunk) >= self.chunk_bytes:
                self._close_chunk_locked()

    def metadata(self, record: MetaRecord) -> None:
        """Write a metadata record (outside chunks, indexed in the summary)."""
        with self._lock:
            def write() -> None:
                data = _serialise(Metadata(name=record.name, metadata=dict(record.data)))
                at = self._emit(data)
                self._stream.flush()
                self._metadata_indexes.append(MetadataIndex(offset=at, length=len(data), name=record.name))
            self._guard("write metadata to", write)

    def attachment(self, record: AttachmentRecord) -> None:
        """Write an attachment (outside chunks, indexed in the summary)."""
        with self._lock:
            def write() -> None:
                data = _serialise(Attachment(create_time=record.create_time_ns, log_time=record.log_time_ns,
                                             name=record.name, media_type=record.media_type, data=record.data))
                at = self._emit(data)
                self._stream.flush()
                self._attachment_indexes.append(AttachmentIndex(
                    offset=at, length=len(data), log_time=record.log_time_ns, create_time=record.create_time_ns,
                    data_size=len(record.data), name=record.name, media_type=record.media_type))
            self._guard("write an attachment to", write)

    # --- chunks -------------------------------------------------------------------------------------

    def close_chunk_if_due(self, now: float | None = None) -> bool:
        """Close the open chunk if it is ``chunk_interval_s`` old; True if one was closed."""
        started = self._chunk_started
        if started is None:
            return False
        if (self._clock() if now is None else now) - started < self.chunk_interval_s:
            return False
        with self._lock:
            if self._chunk_started is None or self.failed is not None or self.finished:
                return False
            self._close_chunk_locked()
        return True

    def close_chunk(self) -> None:
        """Close the open chunk now (if it holds any message) and flush it to the kernel."""
        with self._lock:
            self._close_chunk_locked()

    def _close_chunk_locked(self) -> None:
        if self._chunk_started is None:
            return
        self._guard("write a chunk to", self._write_chunk)
        self._guard("flush", self._stream.flush)
        if self.fsync and self._owns_stream:
            self._guard("fsync", lambda: os.fsync(self._stream.fileno()))
        self.chunks += 1

    def _write_chunk(self) -> None:
        records = self._chunk  # replaced by a new buffer below, once the chunk is in the file
        pairs = self._pairs
        start = min(min(p[0::2]) for p in pairs.values())
        end = max(max(p[0::2]) for p in pairs.values())
        compressed = self._compress(records) if self.compression != "none" else records
        chunk = _serialise(Chunk(
            compression="" if self.compression == "none" else self.compression, data=compressed,
            message_start_time=start, message_end_time=end,
            uncompressed_crc=zlib.crc32(records), uncompressed_size=len(records)))
        chunk_at = self._emit(chunk)
        index_at = self._offset
        indexes = bytearray()
        offsets: dict[int, int] = {}
        for channel_id in sorted(pairs):
            p = pairs[channel_id]
            if _SWAP:
                p.byteswap()
            body = p.tobytes()
            offsets[channel_id] = index_at + len(indexes)
            indexes += _MESSAGE_INDEX.pack(Opcode.MESSAGE_INDEX, 2 + 4 + len(body), channel_id, len(body))
            indexes += body
            self._channel_counts[channel_id] += len(p) // 2
        self._emit(indexes)
        # The chunk is in the file: the state below changes only now, so a failed write leaves the
        # chunk open and counted nowhere.
        self._chunk_indexes += _serialise(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_at,
            chunk_length=len(chunk), message_index_offsets=offsets, message_index_length=len(indexes),
            compression="" if self.compression == "none" else self.compression,
            compressed_size=len(compressed), uncompressed_size=len(records)))
        self._chunk_count += 1
        self._start_time = start if self._start_time is None else min(self._start_time, start)
        self._end_time = max(self._end_time, end)
        self._chunk = bytearray()
        self._pairs = {}
        self._chunk_started = None

    # --- end ----------------------------------------------------------------------------------------

    @property
    def bytes_written(self) -> int:
        """Bytes handed to the file so far (the open chunk not included)."""
        return self._offset

    def finish(self) -> None:
        """Close the last chunk, write the summary (indexes, statistics) and footer, close the file."""
        with self._lock:
            if self.finished:
                return
            self._close_chunk_locked()
            self._guard("write the summary of", self._write_summary)
            self._guard("flush", self._stream.flush)
            if self.fsync and self._owns_stream:
                self._guard("fsync", lambda: os.fsync(self._stream.fileno()))
            self.finished = True
            if self._owns_stream:
                self._guard_close()

    def _write_summary(self) -> None:
        self._emit(_serialise(DataEnd(self._crc)))
        summary_start = self._offset
        summary = bytearray()
        offsets: list[SummaryOffset] = []

        def group(opcode: int, records: list[bytes]) -> None:
            at = len(summary)
            for data in records:
                summary.extend(data)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + at,
                                         group_length=len(summary) - at))

        group(Opcode.SCHEMA, [_serialise(s) for s in self._schemas.values()])
        group(Opcode.CHANNEL, [_serialise(c) for c in self._channel_records])
        group(Opcode.STATISTICS, [_serialise(Statistics(
            attachment_count=len(self._attachment_indexes), channel_count=len(self._channel_records),
            channel_message_counts=dict(self._channel_counts), chunk_count=self._chunk_count,
            message_count=sum(self._channel_counts.values()),
            message_end_time=self._end_time, message_start_time=self._start_time or 0,
            metadata_count=len(self._metadata_indexes), schema_count=len(self._schemas)))])
        group(Opcode.CHUNK_INDEX, [self._chunk_indexes])
        group(Opcode.ATTACHMENT_INDEX, [_serialise(a) for a in self._attachment_indexes])
        group(Opcode.METADATA_INDEX, [_serialise(m) for m in self._metadata_indexes])
        offset_start = summary_start + len(summary)
        for offset in offsets:
            summary.extend(_serialise(offset))
        crc = zlib.crc32(_FOOTER_PREFIX.pack(Opcode.FOOTER, 8 + 8 + 4, summary_start, offset_start),
                         zlib.crc32(summary))
        self._emit(summary, data_section=False)
        self._emit(_serialise(Footer(summary_start=summary_start, summary_offset_start=offset_start,
                                     summary_crc=crc)), data_section=False)
        self._emit(_MAGIC, data_section=False)

    def _guard_close(self) -> None:
        try:
            self._stream.close()
        except OSError as exc:
            self.failed = LakeWriteError(self.path, "close", exc)
            raise self.failed from None

    def abandon(self) -> None:
        """Close the file without a summary (after an error); it stays recoverable up to its last
        complete chunk."""
        if self._owns_stream:
            try:
                self._stream.close()
            except OSError:
                # The buffered tail could not be written either (the disk is full): drop it, the
                # file still ends at a record boundary the recovery can find.
                try:
                    os.close(self._stream.fileno())
                except (OSError, ValueError):
                    pass


def _nothing() -> None:
    return None


def _serialise(record: McapRecord) -> bytes:
    """One record as the library serialises it."""
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()
