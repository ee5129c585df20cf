"""Recovering a session file that was never finished (recorder killed, host down, disk full).

A ``.mcap.part`` file left by a crash has its header, its metadata records and every chunk that was
flushed, then possibly half a chunk; it lacks the summary (indexes, statistics) and footer, so
indexed readers refuse it.  :func:`recover_file` reads it record by record up to the first record
that is cut short, keeps every complete chunk whose CRC holds (a damaged chunk in the middle is
skipped and counted), and writes a new, finished file next to it (``x.mcap`` for ``x.mcap.part``):

* the ``session``, ``software`` and ``configuration`` records are copied;
* every message is copied with its times and sequence number, and counted by sequence number
  exactly as the recorder counts (the same ``stream`` records: the gaps of the part kept);
* the session's events and model announcements, which are recorded as messages, are replayed
  through :class:`storage.session_log.SessionLog`, so the phase, trial, model and evaluation
  records and the model attachment are rebuilt exactly as the recorder would have written them;
* a ``recording`` record says ``recovered = true`` and why the original ended.

The new file is then read back with CRC validation before the report is returned.  The ``.part``
file is kept unless ``remove_partial`` is set: recovery never destroys the only copy of anything.
We do not rely on ``mcap recover`` (Go CLI, not installable here), which has itself produced
unreadable files (foxglove/mcap #1474).
"""

from __future__ import annotations

import fcntl
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

from shared import messages
from storage.lake import Lake, LakeError, finished_name
from storage.mcap_reader import ReadError, verify_file
from storage.mcap_writer import SessionWriter
from storage.recorder import StreamCounts, window_evaluation_records
from storage.session_log import MetaRecord, SessionLog, event_time_ns

__all__ = ["RecoveryReport", "recover_file", "recover_lake", "is_being_written"]

# Records of the original copied as they are; the others are rebuilt from the messages.
_COPIED = ("session", "software", "configuration")


@dataclass
class RecoveryReport:
    """What :func:`recover_file` kept and why the original ended."""

    source: str
    output: str
    messages: int = 0
    chunks: int = 0
    damaged_chunks: int = 0
    undecodable: int = 0
    metadata_copied: int = 0
    attachments: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    lost: int = 0
    ended: str = ""
    complete: bool = False
    skipped: str = ""

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict."""
        return dict(self.__dict__)


def _scan(path: Path, report: RecoveryReport) -> Any:
    """Yield the records of ``path`` (chunks broken up) until the first one that is cut short."""
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise LakeError(f"cannot open {path}: {exc.strerror}") from None
    with f:
        offset = 0
        try:
            for record in StreamReader(f, validate_crcs=False, emit_chunks=True).records:
                offset = f.tell()
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except (CRCValidationError, McapError, ValueError, EOFError) as exc:
                        report.damaged_chunks += 1
                        report.ended = f"damaged chunk skipped ({exc})"
                        continue
                    report.chunks += 1
                    yield from inner
                else:
                    yield record
                    if isinstance(record, Footer):
                        report.complete = True
                        report.ended = "complete (footer present)"
                        return
        except Exception as exc:  # noqa: BLE001 - a crashed file's tail can fail to parse in any way
            size = path.stat().st_size
            report.ended = (f"cut short at byte {offset} of {size} after {report.chunks} complete chunks "
                            f"({type(exc).__name__})")


def is_being_written(fd: int) -> bool:
    """Whether a live process holds the recorder's lock on the open file ``fd``."""
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False  # no flock on this file system: nothing to tell
    fcntl.flock(fd, fcntl.LOCK_UN)
    return False


def recover_file(
    partial: str | os.PathLike[str],
    output: str | os.PathLike[str] | None = None,
    *,
    remove_partial: bool = False,
    compression: str = "zstd",
) -> RecoveryReport:
    """Write a finished copy of an unfinished session file, with everything up to its last complete chunk.

    Parameters
    ----------
    partial
        The ``.mcap.part`` file (or any MCAP file without a summary).
    output
        Where to write; ``x.mcap`` beside ``x.mcap.part`` if None.  Never overwritten.
    remove_partial
        Delete ``partial`` once the output has been read back with CRC validation.
    compression
        Chunk compression of the output.

    Returns
    -------
    RecoveryReport

    Raises
    ------
    LakeError
        If ``partial`` is not an MCAP file, holds no complete record, or ``output`` exists.
    """
    src = Path(partial)
    if not src.is_file():
        raise LakeError(f"no such file to recover: {src}")
    if output is not None:
        out = Path(output)
    elif src.name.endswith(".mcap.part"):
        out = finished_name(src)
    else:
        out = src.with_name(src.stem + ".recovered.mcap")
    report = RecoveryReport(source=str(src), output=str(out))
    if out.exists():
        raise LakeError(f"{out} exists already (recovered before?); recovery never overwrites a file")
    with open(src, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise LakeError(f"{src} is not an MCAP file (its first bytes are not the MCAP magic)")
        if is_being_written(f.fileno()):
            raise LakeError(f"{src} is being written by a live recorder (it holds the file's lock); "
                            "stop it first, or wait for the session to end")

    writer = SessionWriter(out, compression=compression, chunk_interval_s=3600.0, fsync=True)
    try:
        _copy(src, writer, report)
        writer.finish()
    except BaseException:
        writer.abandon()
        try:
            out.unlink()
        except OSError:
            pass
        raise
    try:
        verify_file(out)
    except ReadError as exc:  # pragma: no cover - our own writer's output failing is a bug
        raise LakeError(f"the recovered file {out} does not read back: {exc}") from None
    if remove_partial:
        src.unlink()
    return report


def _copy(src: Path, writer: SessionWriter, report: RecoveryReport) -> None:
    schemas: dict[int, Schema] = {}
    channels: dict[int, tuple[int, type, StreamCounts]] = {}
    session_meta: dict[str, str] = {}
    log: SessionLog | None = None
    last_time = 0
    windows_written: set[tuple[int, str, int]] = set()

    def session_log() -> SessionLog:
        nonlocal log
        if log is None:
            log = SessionLog(
                session_meta.get("session_id", ""), subject=session_meta.get("subject", ""),
                experiment=session_meta.get("experiment", ""), site=session_meta.get("site", ""),
                start_ns=_int_or_zero(session_meta.get("start_ns", "0")),
            )
        return log

    for record in _scan(src, report):
        if isinstance(record, Schema):
            schemas.setdefault(record.id, record)
        elif isinstance(record, Channel):
            if record.id in channels:
                continue
            schema = schemas.get(record.schema_id)
            try:
                kind = messages.message_type(schema.name) if schema is not None else None
            except messages.MessageError:
                kind = None
            if kind is None:
                raise LakeError(f"{src}: channel {record.topic} has no neurogaze schema; cannot recover it")
            new_id = writer.channel(record.topic, kind, dict(record.metadata))
            counts = StreamCounts(record.metadata.get("key", ""), record.topic, kind.DESCRIPTOR.full_name, new_id)
            channels[record.id] = (new_id, kind, counts)
        elif isinstance(record, Message):
            entry = channels.get(record.channel_id)
            if entry is None:
                report.undecodable += 1
                continue
            new_id, kind, counts = entry
            try:
                msg = messages.decode(kind, record.data, key=counts.topic)
            except messages.MessageError:
                report.undecodable += 1
                continue
            writer.write(new_id, record.data, log_time_ns=record.log_time,
                         publish_time_ns=record.publish_time, sequence=record.sequence)
            n = messages.n_samples(msg) if (kind in messages.BLOCK_TYPES or kind is messages.Features) else 1
            counts.observe(msg.header, n)
            report.messages += 1
            report.per_topic[counts.topic] = report.per_topic.get(counts.topic, 0) + 1
            last_time = max(last_time, record.log_time)
            if kind is messages.SessionEvent:
                for meta in session_log().on_event(msg, event_time_ns(msg, record.log_time)):
                    if meta.name != "session":  # the original's session records are copied
                        writer.metadata(meta)
                window_key = (msg.kind, msg.phase, int(msg.trial))
                if window_key not in windows_written:  # the RMSE per minute, as the recorder writes it
                    metas = window_evaluation_records(msg)
                    if metas:
                        windows_written.add(window_key)
                    for meta in metas:
                        writer.metadata(meta)
            elif kind is messages.RobotInfo:
                if msg.arm and session_meta.get("arm") == "":  # the recorder died before filing the arm it saw
                    session_meta["arm"] = msg.arm
                    writer.metadata(MetaRecord("session", dict(session_meta)))
            elif kind is messages.ModelAnnouncement:
                metas, attachments = session_log().on_model(msg, event_time_ns(msg, record.log_time))
                for attachment in attachments:
                    writer.attachment(attachment)
                    report.attachments += 1
                for meta in metas:
                    writer.metadata(meta)
        elif isinstance(record, Metadata):
            if record.name in _COPIED:
                if record.name == "session":
                    session_meta.update(record.metadata)
                    if log is not None:  # an update after the first: keep the log's view current
                        log.subject = record.metadata.get("subject", log.subject)
                        log.experiment = record.metadata.get("experiment", log.experiment)
                writer.metadata(MetaRecord(record.name, dict(record.metadata)))
                report.metadata_copied += 1
        elif isinstance(record, (Header, Attachment, DataEnd, Footer)):
            pass  # attachments are rebuilt from the model announcements among the messages
    if report.messages == 0 and report.metadata_copied == 0:
        raise LakeError(f"{src} holds no complete chunk or record to recover ({report.ended or 'empty'})")
    final_log = session_log()
    for meta in final_log.closing_records():
        writer.metadata(meta)
    for _new_id, _kind, counts in channels.values():
        writer.metadata(counts.record())
        report.lost += counts.tracker.lost
    writer.metadata(MetaRecord("recording", {
        "end_ns": str(last_time),
        "end_reason": f"recovered: {report.ended or 'unfinished'}",
        "messages": str(report.messages),
        "recovered": "true",
        "damaged_chunks": str(report.damaged_chunks),
    }))


def recover_lake(lake: Lake, *, remove_partial: bool = False) -> list[RecoveryReport]:
    """Recover every ``.mcap.part`` of the lake that has no finished file beside it.

    A file still being written by a live recorder is a ``.part`` too; it is skipped (the recorder
    holds an advisory lock on it, released by the kernel when the recorder dies).
    """
    reports = []
    for part in lake.files(partial=True):
        out = finished_name(part)
        if out.exists():
            reports.append(RecoveryReport(source=str(part), output=str(out), skipped="already recovered"))
            continue
        try:
            reports.append(recover_file(part, remove_partial=remove_partial))
        except LakeError as exc:
            reports.append(RecoveryReport(source=str(part), output="", skipped=str(exc)))
    return reports


def _int_or_zero(text: str | None) -> int:
    """A metadata integer of a damaged file: 0 (unknown) when it is not a number."""
    try:
        return int(text or 0)
    except ValueError:
        return 0
