"""The recorder's logic: bus payloads in, one MCAP file per session out, every gap counted.

:class:`Recorder` is fed ``(key, payload, receipt time)`` triples by the recorder service
(``services/recorder``), which owns the Zenoh subscription; everything here is testable without a
bus.  What it does with each payload:

1. **Route** the key to its stream and message type through :data:`shared.keys.STREAMS` (a key of no
   known stream is counted as ``unknown_key`` and logged once).
2. **Decode and check** it with :func:`shared.messages.decode` (a foreign or malformed payload is
   counted, never written, never raised), and count it in the service's health by sequence number
   (lost, reordered, duplicates, restarts), so drops are visible while recording.
3. **Decide the session** (see below), open or finish files accordingly.
4. **Write** the payload unchanged to the session file's channel for that key, with
   ``log_time`` = the message's acquisition time (the reference clock, so streams from different
   hosts line up), falling back to its send time, then to the receipt time; ``publish_time`` = its
   send time (else receipt); ``sequence`` = its header's sequence number.  Events and model
   announcements also become metadata records and the model an attachment
   (:class:`storage.session_log.SessionLog`); the RMSE per minute a ``PHASE_END`` event carries
   becomes ``window_evaluation`` records (:func:`window_evaluation_records`).

Sessions
--------
* With a fixed ``session_id`` (``neurogaze recorder --session-id ID``) the file opens at
  :meth:`Recorder.start` (so an unwritable lake fails at once), takes every message whose header
  carries that id or none, and finishes at that session's ``SESSION_END`` (after ``end_grace_s``,
  for messages still in flight on other keys) or when the recorder stops; :attr:`Recorder.done`
  is then set.
* Without one, a ``SESSION_START`` event, or the first message carrying a new session id, opens a
  file; ``SESSION_END`` finishes it (after the grace period); a new session id finishes the current
  file and opens the next.  Messages without a session id go to the open file, or, with none open,
  are counted as ``outside_session``.
* :class:`StreamInfo`, :class:`RobotInfo` and :class:`ModelAnnouncement` messages are state, not
  data: they go into the open file whatever session id they carry (an announcement's is its
  training session's), never open or end one, and the latest of each stream, the robot's latest
  and the last models are written again at the start of every file, so a session that starts after
  its acquisition still has its channel names, its arm (the ``session`` record's ``arm``) and the
  model it decodes with.

Files are written as ``.mcap.part`` and renamed to ``.mcap`` when finished (into the subject's
folder if the subject became known only later).  A write error (disk full, folder gone) stops
recording: the file is left recoverable, :attr:`Recorder.failed` holds the error and ``done`` is
set, so the service exits non-zero and the session notices, instead of dropping data silently.
The same happens, with a properly finished file, when free space falls below ``min_free_mb``.
"""

from __future__ import annotations

import importlib.metadata
import json
import logging
import os
import platform
import shutil
import socket
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import shared
from shared import keys, messages
from shared.service.stats import SequenceTracker, ServiceStats, StreamStats
from storage.lake import UNKNOWN_SUBJECT, Lake, LakeError, finished_name
from storage.mcap_writer import MCAP_VERSION, LakeWriteError, SessionWriter
from storage.session_log import MetaRecord, SessionLog, event_time_ns

__all__ = ["RecorderOptions", "StreamCounts", "Recorder", "topic_of", "software_record", "window_evaluation_records"]

_log = logging.getLogger("neurogaze.recorder")


def topic_of(stream: str) -> str:
    """MCAP topic of a stream: ``/eeg/raw`` for ``eeg/raw`` (the site is in the session record)."""
    return "/" + stream


def software_record() -> MetaRecord:
    """The ``software`` metadata record: versions and host of the writing process."""
    try:
        zenoh_version = importlib.metadata.version("eclipse-zenoh")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - zenoh is a dependency
        zenoh_version = ""
    return MetaRecord("software", {
        "neurogaze": shared.__version__,
        "python": platform.python_version(),
        "mcap": MCAP_VERSION,
        "zenoh": str(zenoh_version),
        "host": socket.gethostname(),
        "pid": str(os.getpid()),
    })


def window_evaluation_records(msg: Any) -> list[MetaRecord]:
    """The ``window_evaluation`` records of a ``PHASE_END`` or ``TRIAL_END`` event: one per window of
    its ``detail_json``'s ``window_rmse_cm`` (eq. 26 per minute, :func:`shared.metrics.window_rmse`).

    Each record: ``phase``, ``trial``, ``model_version``, ``window`` (0, 1, ... in time order),
    ``start_s``, ``end_s`` (seconds from the phase's first scored sample), ``samples``,
    ``rmse_m_x``, ``rmse_m_y``, ``rmse_m_z`` (metres, as the ``evaluation`` record).  An event
    without them, or with a detail of another shape, gives none (the phase's ``evaluation`` record
    is made, or refused, by :class:`storage.session_log.SessionLog` as before).
    """
    if msg.kind not in (messages.EventKind.PHASE_END, messages.EventKind.TRIAL_END) or not msg.detail_json:
        return []
    try:
        detail = json.loads(msg.detail_json)
        windows = detail.get("window_rmse_cm") if isinstance(detail, dict) else None
        if not isinstance(windows, list):
            return []
        out = []
        for k, w in enumerate(windows):
            rmse = w["rmse_cm"]
            out.append(MetaRecord("window_evaluation", {
                "phase": msg.phase, "trial": str(int(msg.trial)), "model_version": str(detail.get("model_version", "")),
                "window": str(k), "start_s": repr(float(w["start_s"])), "end_s": repr(float(w["end_s"])),
                "samples": str(int(w["samples"])),
                **{f"rmse_m_{a}": repr(float(rmse[a]) / 100.0) for a in ("x", "y", "z")},
            }))
        return out
    except (ValueError, KeyError, TypeError):
        return []


@dataclass(frozen=True)
class RecorderOptions:
    """How the recorder writes (the ``[recorder]`` configuration section)."""

    compression: str = "zstd"
    chunk_bytes: int = 4 << 20
    chunk_interval_s: float = 1.0
    fsync: bool = True
    end_grace_s: float = 1.0
    min_free_mb: float = 64.0

    @classmethod
    def from_section(cls, section: Any) -> RecorderOptions:
        """Options from a ``[recorder]`` configuration table."""
        return cls(
            compression=str(section["compression"]),
            chunk_bytes=int(section["chunk_bytes"]),
            chunk_interval_s=float(section["chunk_interval_s"]),
            fsync=bool(section["fsync"]),
            end_grace_s=float(section["end_grace_s"]),
            min_free_mb=float(section["min_free_mb"]),
        )


def _samples_of(kind: type) -> Callable[[Any], int]:
    if kind in messages.BLOCK_TYPES or kind is messages.Features:
        return messages.n_samples
    return lambda _msg: 1


@dataclass
class StreamCounts:
    """One channel of one file: messages, samples, and the gaps counted by sequence number."""

    key: str
    topic: str
    message_type: str
    channel_id: int
    tracker: SequenceTracker = field(default_factory=SequenceTracker)
    messages: int = 0
    samples: int = 0
    first_sample_index: int = -1
    next_sample_index: int = -1
    skipped_samples: int = 0

    def observe(self, header: Any, n_samples: int) -> None:
        """Count one message."""
        self.count(header.publisher_id, header.seq, header.sample_index, n_samples)

    def count(self, publisher_id: int, seq: int, index: int, n_samples: int) -> None:
        """Count one message from its header's stamps (read once by the caller: a field read of a
        protobuf message costs more than the counting)."""
        self.messages += 1
        self.samples += n_samples
        self.tracker.observe(publisher_id, seq)
        if self.first_sample_index < 0:
            self.first_sample_index = index
        elif index > self.next_sample_index >= 0:
            self.skipped_samples += index - self.next_sample_index
        if index >= self.next_sample_index:
            self.next_sample_index = index + n_samples

    def record(self) -> MetaRecord:
        """The ``stream`` metadata record."""
        t = self.tracker
        return MetaRecord("stream", {
            "topic": self.topic,
            "key": self.key,
            "message_type": self.message_type,
            "messages": str(self.messages),
            "samples": str(self.samples),
            "lost": str(t.lost),
            "reordered": str(t.reordered),
            "duplicates": str(t.duplicates),
            "restarts": str(t.restarts),
            "first_sample_index": str(self.first_sample_index),
            "last_sample_index": str(self.next_sample_index - 1 if self.next_sample_index >= 0 else -1),
            "skipped_samples": str(self.skipped_samples),
        })


@dataclass
class _Route:
    stream: str
    topic: str
    kind: type
    samples: Callable[[Any], int]
    health: StreamStats | None
    data: bool = field(init=False)  # a sample stream: no session state in its messages

    def __post_init__(self) -> None:
        self.data = self.kind not in (messages.StreamInfo, messages.ModelAnnouncement, messages.SessionEvent)


@dataclass
class _SessionFile:
    session_id: str
    part: Path
    subject_at_open: str
    writer: SessionWriter
    log: SessionLog
    streams: dict[str, StreamCounts] = field(default_factory=dict)
    end_deadline: float | None = None
    windows_written: set[tuple[int, str, int]] = field(default_factory=set)
    counts: dict[str, int] = field(default_factory=lambda: {
        "malformed": 0, "outside_session": 0, "other_session": 0, "unknown_key": 0})


class Recorder:
    """Writes the session files of one site from the payloads it is fed.

    Parameters
    ----------
    lake
        Where files go.
    site
        Site whose keys are recorded (``neurogaze/<site>/...``).
    options
        How files are written.
    session_id, subject, experiment
        Record only this session (see the module docstring); subject and experiment may also come
        from its ``SESSION_START`` event.
    recorder_config
        The resolved configuration, written into each file's ``configuration`` record.
    stats
        The service's stats: per-key subscription counts (lost, malformed...) and the recorder's
        counters appear in its health.
    on_finished
        Called with the path of each finished file (the service asks the catalog owner to index it).
    clock_ns, monotonic
        Wall clock (ns) and monotonic clock (s), injectable for tests.
    """

    def __init__(
        self,
        lake: Lake,
        site: str,
        options: RecorderOptions | None = None,
        *,
        session_id: str = "",
        subject: str = "",
        experiment: str = "",
        recorder_config: dict[str, Any] | None = None,
        stats: ServiceStats | None = None,
        health_window: int = 4096,
        on_finished: Callable[[Path], None] | None = None,
        log: logging.Logger | None = None,
        clock_ns: Callable[[], int] = time.time_ns,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.lake = lake
        self.site = keys.check_site(site)
        self.options = options or RecorderOptions()
        self.fixed_session = session_id
        self.subject = subject
        self.experiment = experiment
        self.recorder_config = recorder_config or {}
        self.stats = stats or ServiceStats("recorder")
        self.on_finished = on_finished
        self.log = log or _log
        self._clock_ns = clock_ns
        self._monotonic = monotonic
        self._lock = threading.RLock()
        self._routes: dict[str, _Route] = {}
        for row in keys.STREAMS:
            key = keys.key(self.site, row.stream)
            kind = messages.message_type(row.message)
            health = self.stats.stream(key, kind.DESCRIPTOR.full_name, "subscribed", "fifo", health_window)
            self._routes[key] = _Route(row.stream, topic_of(row.stream), kind, _samples_of(kind), health)
        self._info: OrderedDict[str, tuple[bytes, Any, int]] = OrderedDict()
        self._models: OrderedDict[str, tuple[str, bytes, Any, int]] = OrderedDict()
        self._open: _SessionFile | None = None
        self._ended: OrderedDict[str, None] = OrderedDict()  # recently finished session ids
        self._unknown_logged: set[str] = set()
        self._bad_logs = 0
        self._last_space_check = 0.0
        self.finished_files: list[Path] = []
        self.failed: LakeError | None = None
        self.done = threading.Event()

    # --- life cycle ---------------------------------------------------------------------------------

    def start(self) -> None:
        """Check the lake is writable; with a fixed session, open its file now.

        Raises
        ------
        LakeError
            If the lake root cannot be created or written, or holds too little free space.
        """
        self.lake.ensure_writable()
        self._check_space(self.lake.root)
        if self.fixed_session:
            with self._lock:
                self._open_file(self.fixed_session, self.subject, self.experiment, self._clock_ns())

    @property
    def recording(self) -> Path | None:
        """The ``.part`` file being written, if any."""
        current = self._open
        return current.part if current is not None else None

    def close(self, reason: str = "recorder stopped") -> Path | None:
        """Finish the open file (if any); returns its final path."""
        with self._lock:
            current = self._open
            if current is None:
                return None
            return self._finish(current, reason)

    # --- the hot path -------------------------------------------------------------------------------

    def on_sample(self, key: str, payload: bytes, receipt_ns: int) -> None:
        """Record one payload that arrived on ``key`` at ``receipt_ns`` (wall clock, ns)."""
        self.on_samples(((key, payload),), receipt_ns)

    def on_samples(self, samples: Iterable[tuple[str, bytes]], receipt_ns: int) -> None:
        """Record a burst of ``(key, payload)`` that arrived by ``receipt_ns`` (wall clock, ns), in order.

        The recorder's lock is taken once per burst and the chunk clock read once: the service
        drains its queue in bursts, and per message these cost about as much as the writing.
        """
        routes = self._routes
        decode = messages.decode
        with self._lock:
            for key, payload in samples:
                route = routes.get(key)
                if route is None:
                    self._unknown(key)
                    continue
                try:
                    msg = decode(route.kind, payload, key=key)
                except messages.MessageError as exc:
                    self._malformed(key, route, exc)
                    continue
                h = msg.header
                n_samples = route.samples(msg)
                publisher, seq, index, acq, send = h.publisher_id, h.seq, h.sample_index, h.acq_time_ns, h.send_time_ns
                if route.health is not None:
                    route.health.on_received(publisher, seq, index, acq, send, receipt_ns, n_samples)
                if self.failed is not None:
                    continue  # still counted in health: the file is closed, the bus is not
                try:
                    current = self._open
                    if route.data and current is not None:
                        # The common case, first: a sample of a stream already in the open file.
                        counts = current.streams.get(key)
                        sid = h.session_id
                        if counts is not None and (not sid or sid == current.session_id):
                            current.writer.write(counts.channel_id, payload, log_time_ns=acq or send or receipt_ns,
                                                 publish_time_ns=send or receipt_ns, sequence=seq)
                            counts.count(publisher, seq, index, n_samples)
                            continue
                    self._record(key, route, payload, msg, receipt_ns, n_samples)
                except LakeError as exc:
                    self._fail(exc)
            current = self._open
            if current is not None and self.failed is None:
                try:
                    current.writer.close_chunk_if_due()
                except LakeError as exc:
                    self._fail(exc)

    def _unknown(self, key: str) -> None:
        self._count("unknown_key")
        if key not in self._unknown_logged and len(self._unknown_logged) < 100:
            self._unknown_logged.add(key)
            self.log.warning("unknown key not recorded", extra={"key": key})

    def _malformed(self, key: str, route: _Route, exc: messages.MessageError) -> None:
        if route.health is not None:
            route.health.on_malformed()
        self._count("malformed")
        self._bad_logs += 1
        if self._bad_logs <= 10 or self._bad_logs % 1000 == 0:
            self.log.error("refused payload", extra={"key": key, "reason": str(exc)})

    def _record(self, key: str, route: _Route, payload: bytes, msg: Any, receipt_ns: int, n_samples: int) -> None:
        h = msg.header
        sid = h.session_id
        kind = route.kind
        if kind is messages.StreamInfo or kind is messages.RobotInfo:
            self._info[key] = (payload, msg, receipt_ns)
        elif kind is messages.ModelAnnouncement and msg.model_version:
            self._models[msg.model_version] = (key, payload, msg, receipt_ns)
            while len(self._models) > 8:
                self._models.popitem(last=False)
        current = self._open
        if kind is messages.StreamInfo or kind is messages.RobotInfo or kind is messages.ModelAnnouncement:
            # State, not data: it belongs to whatever session is open (and is kept for the next ones);
            # its header's session id (a model's training session) never opens or ends a session.
            if current is not None:
                self._write(current, key, route, payload, msg, receipt_ns, n_samples)
                if kind is messages.ModelAnnouncement:
                    self._write_model(current, msg, receipt_ns)
                elif kind is messages.RobotInfo:
                    for record in current.log.on_robot(msg):  # the session's arm
                        current.writer.metadata(record)
                current.writer.close_chunk_if_due()
            return
        is_start = kind is messages.SessionEvent and msg.kind == messages.EventKind.SESSION_START
        if self.fixed_session:
            if sid and sid != self.fixed_session:
                self._count("other_session")
                return
            if current is None:  # the fixed session is over
                self._count("other_session" if sid else "outside_session")
                return
        else:
            if sid and (current is None or sid != current.session_id):
                if sid in self._ended and not is_start:
                    self._count("other_session")  # a straggler of a finished session
                    return
                if current is not None:  # a new session id: the current session is over
                    self._finish(current, f"next session {sid}")
                subject = msg.subject if is_start else ""
                experiment = msg.experiment if is_start else ""
                current = self._open_file(sid, subject, experiment, event_time_ns(msg, receipt_ns))
            elif current is None:
                self._count("outside_session")
                return
        self._write(current, key, route, payload, msg, receipt_ns, n_samples)
        if kind is messages.SessionEvent:
            t = event_time_ns(msg, receipt_ns)
            for record in current.log.on_event(msg, t):
                current.writer.metadata(record)
            window_key = (msg.kind, msg.phase, int(msg.trial))
            if window_key not in current.windows_written:  # a repeated event is not written twice
                records = window_evaluation_records(msg)
                if records:
                    current.windows_written.add(window_key)
                for record in records:
                    current.writer.metadata(record)
            if msg.kind == messages.EventKind.SESSION_START and msg.detail_json:
                current.writer.metadata(current.log.configuration_record(self.recorder_config))
            if msg.kind == messages.EventKind.SESSION_END and (not sid or sid == current.session_id):
                current.end_deadline = self._monotonic() + self.options.end_grace_s
        current.writer.close_chunk_if_due()

    def _write(self, current: _SessionFile, key: str, route: _Route, payload: bytes, msg: Any,
               receipt_ns: int, n_samples: int) -> None:
        h = msg.header
        counts = current.streams.get(key)
        if counts is None:
            channel_id = current.writer.channel(route.topic, route.kind, {"key": key, "stream": route.stream})
            counts = current.streams[key] = StreamCounts(key, route.topic, route.kind.DESCRIPTOR.full_name, channel_id)
        send = h.send_time_ns
        current.writer.write(counts.channel_id, payload, log_time_ns=h.acq_time_ns or send or receipt_ns,
                             publish_time_ns=send or receipt_ns, sequence=h.seq)
        counts.observe(h, n_samples)

    def _write_model(self, current: _SessionFile, msg: Any, receipt_ns: int) -> None:
        records, attachments = current.log.on_model(msg, event_time_ns(msg, receipt_ns))
        for attachment in attachments:
            current.writer.attachment(attachment)
        for record in records:
            current.writer.metadata(record)

    def _count(self, name: str) -> None:
        self.stats.count(name)
        current = self._open
        if current is not None and name in current.counts:
            current.counts[name] += 1

    # --- files --------------------------------------------------------------------------------------

    def _check_space(self, folder: Path) -> None:
        need = self.options.min_free_mb
        if need <= 0:
            return
        try:
            free_mb = shutil.disk_usage(folder).free / 2**20
        except OSError as exc:
            raise LakeError(f"cannot check free space of {folder}: {exc.strerror}") from None
        if free_mb < need:
            raise LakeError(
                f"only {free_mb:.0f} MB free under {folder}; the recorder needs recorder.min_free_mb = "
                f"{need:g} MB to start or continue a session"
            )

    def _open_file(self, session_id: str, subject: str, experiment: str, start_ns: int) -> _SessionFile:
        subject = subject or self.subject
        experiment = experiment or self.experiment
        part = self.lake.session_path(subject or UNKNOWN_SUBJECT, session_id, start_ns, partial=True)
        try:
            part.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise LakeWriteError(part.parent, "create the folder", exc) from None
        self._check_space(part.parent)
        o = self.options
        writer = SessionWriter(part, compression=o.compression, chunk_bytes=o.chunk_bytes,
                               chunk_interval_s=o.chunk_interval_s, fsync=o.fsync, clock=self._monotonic)
        log = SessionLog(session_id, subject=subject, experiment=experiment, site=self.site, start_ns=start_ns)
        for _payload, info, _receipt in self._info.values():
            if isinstance(info, messages.RobotInfo) and info.arm:  # the arm the robot announced last
                log.arm = info.arm
        current = _SessionFile(session_id, part, subject, writer, log)
        self._open = current
        writer.metadata(log.session_record())
        writer.metadata(software_record())
        writer.metadata(log.configuration_record(self.recorder_config))
        self.stats.set("recording", 1)
        self.log.info("file opened", extra={"path": str(part), "session_id": session_id, "subject": subject})
        # What a session needs from before it began: the streams' headers and the models in use.
        for key, (payload, msg, receipt_ns) in list(self._info.items()):
            self._write(current, key, self._routes[key], payload, msg, receipt_ns, 1)
        for key, payload, msg, receipt_ns in list(self._models.values()):
            self._write(current, key, self._routes[key], payload, msg, receipt_ns, 1)
            self._write_model(current, msg, receipt_ns)
        return current

    def _finish(self, current: _SessionFile, reason: str) -> Path:
        writer, log = current.writer, current.log
        self._open = None
        self._ended[current.session_id] = None
        while len(self._ended) > 64:
            self._ended.popitem(last=False)
        end_ns = self._clock_ns()
        lost = sum(c.tracker.lost for c in current.streams.values())
        try:
            for record in log.closing_records():
                writer.metadata(record)
            for counts in current.streams.values():
                writer.metadata(counts.record())
            writer.metadata(MetaRecord("recording", {
                "end_ns": str(end_ns),
                "end_reason": reason,
                "messages": str(writer.messages),
                **{k: str(v) for k, v in current.counts.items()},
                "recovered": "false",
                "chunk_interval_s": repr(self.options.chunk_interval_s),
            }))
            writer.finish()
        except LakeError:
            writer.abandon()
            self._open = current  # so that _fail names the file left behind
            raise
        final = self._final_path(current)
        self.finished_files.append(final)
        self.stats.count("files_finished")
        self.stats.set("recording", 0)
        self.stats.count("messages_written", writer.messages)
        self.stats.count("chunks_written", writer.chunks)
        self.log.info("file finished", extra={
            "path": str(final), "session_id": current.session_id, "messages": writer.messages,
            "chunks": writer.chunks, "lost": lost, "reason": reason, "bytes": final.stat().st_size})
        if self.fixed_session:
            self.done.set()
        if self.on_finished is not None:
            try:
                self.on_finished(final)
            except Exception:  # indexing is a convenience; the file is safe either way
                self.log.exception("on_finished failed", extra={"path": str(final)})
        return final

    def _final_path(self, current: _SessionFile) -> Path:
        subject = current.log.subject
        if (subject or UNKNOWN_SUBJECT) == (current.subject_at_open or UNKNOWN_SUBJECT):
            final = finished_name(current.part)
        else:  # the subject became known during the session: file it in its own folder
            final = self.lake.session_path(subject, current.session_id, current.log.start_ns)
            try:
                final.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise LakeWriteError(final.parent, "create the folder", exc) from None
        try:
            os.link(current.part, final)  # fails rather than overwrite an existing file
            os.unlink(current.part)
        except OSError as exc:
            raise LakeWriteError(final, "rename the finished file to", exc) from None
        return final

    def _fail(self, exc: LakeError) -> None:
        self.failed = exc
        self.stats.count("write_errors")
        current = self._open
        self._open = None
        if current is not None:
            current.writer.abandon()
        self.log.error("recording stopped", extra={
            "error": str(exc), "path": str(current.part) if current else "",
            "recover": f"neurogaze lake recover {current.part}" if current else ""})
        self.done.set()

    # --- timer --------------------------------------------------------------------------------------

    def tick(self) -> None:
        """Close a chunk that is due, finish a session whose end grace has passed, watch free space.

        Call a few times per second (the service's main loop does).
        """
        with self._lock:
            current = self._open
            if current is None or self.failed is not None:
                return
            now = self._monotonic()
            try:
                if current.end_deadline is not None and now >= current.end_deadline:
                    self._finish(current, "session end")
                    return
                current.writer.close_chunk_if_due(now)
                if now - self._last_space_check >= 1.0:
                    self._last_space_check = now
                    try:
                        self._check_space(current.part.parent)
                    except LakeError as exc:
                        self._finish(current, f"stopped: {exc}")
                        self.failed = exc
                        self.log.error("recording stopped", extra={"error": str(exc)})
                        self.done.set()
                        return
                self.stats.set("bytes_written", current.writer.bytes_written)
                self.stats.set("session_lost", sum(c.tracker.lost for c in current.streams.values()))
            except LakeError as exc:
                self._fail(exc)
