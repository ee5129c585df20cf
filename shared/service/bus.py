"""The Zenoh side of a service: session settings, publishers that do not drop, subscribers with a
stated queue policy.

Why these choices (measured on this machine, see ``shared/reference/zenoh-mcap.md``): a publisher
declared with Zenoh's defaults uses congestion control DROP and lost up to 16,000 of 20,000 messages
in a tight loop, silently; RELIABLE + BLOCK lost none.  So :class:`Publisher` is RELIABLE + BLOCK
unless it is declared for display (``lossless=False``, Zenoh's defaults).

Every subscriber states what happens when its consumer falls behind (:class:`QueuePolicy`):

* ``FIFO``: a bounded queue and a worker thread; when full, Zenoh's delivery waits (and, through
  BLOCK, the publisher): nothing is lost.  For the recorder, the decoder, anything that must see every
  sample.
* ``RING``: newest only; when full, the oldest sample is dropped and counted as ``superseded`` in
  health (not lost).  For consumers that want the latest value, such as the controller's joint
  states.
* ``INLINE``: the handler runs on the Zenoh thread that read the sample off the network (a
  ``zenoh.handlers.Callback`` with ``indirect=False``; zenoh-python's own default would hand every
  sample to a Python thread of its own: one more wake-up per message): no thread hop, the lowest
  latency and CPU, but a slow handler stalls every delivery of that session, and a handler must not
  wait for a reply from the bus (a query), which that very thread would have to read.  For short
  handlers, and for the real-time path whose handler ends in a blocking put.

  Zenoh's threads are not Python's: each callback enters Python through ``PyGILState_Ensure``, and
  a thread that holds no Python thread state gets a new one, which ``PyGILState_Release`` destroys
  when the callback returns, with the 16 KiB frame stack it mapped (``mmap`` and ``munmap``, page
  faults, a TLB shoot-down).  Measured in the live controller: 8,000 page faults a second, every
  one in ``_PyThreadState_BumpFramePointerSlow`` on Zenoh's ``rx`` thread.  So the first inline
  callback on a thread keeps its thread state for good (:func:`_keep_thread_state`).
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Any

import zenoh

from shared import messages
from shared.messages import MessageError
from shared.service.config import Config, ConfigError
from shared.service.stats import ServiceStats, StreamStats

__all__ = [
    "BusError",
    "QueuePolicy",
    "ZenohSettings",
    "message_encoding",
    "open_session",
    "Publisher",
    "Subscription",
]

_MODES = ("router", "peer", "client")
_MULTICAST = ("auto", "on", "off")
_kept = threading.local()  # per Python thread state: is it kept alive between callbacks?


def _keep_thread_state() -> None:
    """Keep the calling thread's Python thread state (and its frame stack) alive after this callback.

    One more ``PyGILState_Ensure``, never released: the thread's count of holders stays above zero,
    so the ``PyGILState_Release`` that ends each callback only releases the GIL.  For threads that
    Zenoh owns, which run for the session's life.  Call it once per thread (``_kept.kept`` says
    whether it ran); a thread that already keeps its state (a Python thread) would only get its
    count raised, which is harmless.
    """
    ctypes.pythonapi.PyGILState_Ensure()
    _kept.kept = True


class BusError(RuntimeError):
    """Zenoh could not do what a service asked (connect, declare, query), said in one line."""


class QueuePolicy(Enum):
    """What a subscriber's queue does when its consumer falls behind (see the module docstring)."""

    FIFO = "fifo"
    RING = "ring"
    INLINE = "inline"


@dataclass(frozen=True)
class ZenohSettings:
    """Mode and endpoints of a Zenoh session, from the ``[zenoh]`` configuration section.

    Multicast scouting is turned off whenever endpoints are given (``multicast_scouting="auto"``), so
    that a deployment uses only the endpoints it documents.
    """

    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: str = "auto"
    connect_timeout_ms: int = 10000
    config_file: str = ""

    def __post_init__(self) -> None:
        if self.mode not in _MODES:
            raise ConfigError(f"zenoh.mode must be one of {', '.join(_MODES)}, got {self.mode!r}")
        if self.multicast_scouting not in _MULTICAST:
            raise ConfigError(
                f"zenoh.multicast_scouting must be one of {', '.join(_MULTICAST)}, got {self.multicast_scouting!r}"
            )
        for endpoint in self.connect + self.listen:
            if "/" not in endpoint:
                raise ConfigError(f"a Zenoh endpoint looks like tcp/HOST:PORT, got {endpoint!r}")

    @classmethod
    def from_config(cls, config: Config, section: str = "zenoh") -> ZenohSettings:
        """Settings from a configuration section with the keys of ``[zenoh]``."""
        table = config.section(section)
        return cls(
            mode=table["mode"],
            connect=tuple(table["connect"]),
            listen=tuple(table["listen"]),
            multicast_scouting=table["multicast_scouting"],
            connect_timeout_ms=int(table["connect_timeout_ms"]),
            config_file=table["config_file"],
        )

    @property
    def multicast(self) -> bool:
        """Whether multicast scouting is on."""
        if self.multicast_scouting == "auto":
            return not (self.connect or self.listen)
        return self.multicast_scouting == "on"

    def to_zenoh(self) -> zenoh.Config:
        """The ``zenoh.Config`` for these settings (on top of ``config_file`` if one is given)."""
        if self.config_file:
            try:
                conf = zenoh.Config.from_file(self.config_file)
            except Exception as exc:  # zenoh raises its own ZError for unreadable or invalid files
                raise ConfigError(f"Zenoh config file {self.config_file}: {exc}") from None
        else:
            conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast))
        if self.connect:
            conf.insert_json5("connect/timeout_ms", json.dumps(self.connect_timeout_ms))
        return conf


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a Zenoh session; a failure (no router reachable, port taken) is one clear :class:`BusError`."""
    conf = settings.to_zenoh()
    try:
        return zenoh.open(conf)
    except Exception as exc:
        where = []
        if settings.connect:
            where.append(f"connect to {', '.join(settings.connect)}")
        if settings.listen:
            where.append(f"listen on {', '.join(settings.listen)}")
        text = str(exc).split(" at /", 1)[0]  # drop the Rust source location
        raise BusError(
            f"cannot open a Zenoh {settings.mode} session ({'; '.join(where) or 'scouting'}): {text}"
        ) from None


def message_encoding(kind: Any) -> zenoh.Encoding:
    """Zenoh encoding of a neurogaze message type: ``application/protobuf;neurogaze.v1.<Type>``."""
    return zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(messages.full_name(kind))


# Encodings accepted besides a type's own: none given, or protobuf without a schema (a foreign
# publisher that does not label its type); the payload checks of decode still apply.
_UNLABELLED = (zenoh.Encoding.ZENOH_BYTES, zenoh.Encoding.APPLICATION_PROTOBUF)


def _samples_counter(kind: type) -> Callable[[Any], int]:
    if kind in messages.BLOCK_TYPES or kind is messages.Features:
        return messages.n_samples
    return lambda _msg: 1


class Publisher:
    """Publishes messages of one type on one key, stamping each header.

    ``put`` fills ``header.seq`` (0, 1, 2, ...), ``header.publisher_id`` (random per instance) and
    ``header.send_time_ns``; the caller fills ``sample_index``, ``acq_time_ns`` and ``session_id``.

    Parameters
    ----------
    session
        An open Zenoh session.
    key
        Key expression to publish on (see :mod:`shared.keys`).
    kind
        Message class (or name) of every message put.
    lossless
        True (default): RELIABLE + CongestionControl.BLOCK, express (no batching delay): ``put``
        waits when the network or a subscriber's FIFO is full, and nothing is dropped.  False:
        Zenoh's default QoS (DROP under congestion), for display-only topics.
    express
        Send each message at once rather than batching (lower latency; bulk replay may prefer False).
    stats
        Where published counts go (health); a private one if None.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        kind: Any,
        *,
        lossless: bool = True,
        express: bool = True,
        stats: StreamStats | None = None,
    ) -> None:
        self.kind = messages.message_type(kind)
        self.key = key
        self.lossless = lossless
        self.encoding = message_encoding(self.kind)
        self.publisher_id = int.from_bytes(os.urandom(8), "little") or 1
        self.stats = stats or StreamStats(key, self.kind.DESCRIPTOR.full_name, "published",
                                          "block" if lossless else "drop")
        self._count_samples = _samples_counter(self.kind)
        self._seq = 0
        self._lock = threading.Lock()
        self._wanted = True
        self._wanted_listener: Any = None
        try:
            if lossless:
                self._pub = session.declare_publisher(
                    key,
                    encoding=self.encoding,
                    reliability=zenoh.Reliability.RELIABLE,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    express=express,
                )
            else:
                self._pub = session.declare_publisher(key, encoding=self.encoding)
        except Exception as exc:
            raise BusError(f"cannot declare a publisher on {key!r}: {exc}") from None

    @property
    def seq(self) -> int:
        """Sequence number the next message will get (= messages put so far)."""
        return self._seq

    def put(self, msg: Any) -> None:
        """Stamp, encode and publish ``msg`` (a :data:`kind` message); MessageError if it is not one.

        Thread-safe: concurrent callers get distinct, increasing sequence numbers.
        """
        if type(msg) is not self.kind:
            raise MessageError(
                f"publisher on {self.key} sends {self.kind.DESCRIPTOR.full_name}, got {type(msg).__name__}"
            )
        header = msg.header
        with self._lock:
            header.seq = self._seq
            self._seq += 1
            header.publisher_id = self.publisher_id
            now = time.time_ns()
            header.send_time_ns = now
            payload = messages.encode(msg)
            self._pub.put(payload)
        self.stats.on_published(now, self._count_samples(msg))

    def has_subscribers(self) -> bool:
        """Whether any subscriber matches this publisher's key right now."""
        return bool(self._pub.matching_status.matching)

    @property
    def wanted(self) -> bool:
        """Whether a subscriber matches right now, kept current by Zenoh's matching notifications
        (after the first call, a read is an attribute load).  For streams that only a recorder or
        a display reads: skip building a message nobody would receive."""
        if self._wanted_listener is None and self._pub is not None:
            def on_status(status: Any) -> None:
                self._wanted = bool(status.matching)

            self._wanted_listener = self._pub.declare_matching_listener(on_status)
            # After declaring, so that no change falls between the reading and the listener.
            self._wanted = self.has_subscribers()
        return self._wanted

    def wait_for_subscribers(self, timeout: float) -> bool:
        """Wait (on Zenoh's matching notification, not by polling) until a subscriber matches.

        Returns True if one matches, False after ``timeout`` seconds.
        """
        matched = threading.Event()

        def on_status(status: Any) -> None:
            if status.matching:
                matched.set()

        listener = self._pub.declare_matching_listener(on_status)
        try:
            if self.has_subscribers():
                return True
            return matched.wait(timeout)
        finally:
            listener.undeclare()

    def close(self) -> None:
        """Undeclare the publisher (idempotent)."""
        listener, self._wanted_listener = self._wanted_listener, None
        if listener is not None:
            try:
                listener.undeclare()
            except Exception:  # gone with the session
                pass
        pub, self._pub = self._pub, None
        if pub is not None:
            try:
                pub.undeclare()
            except Exception:  # the session may already be closed: nothing left to undeclare
                pass


class Subscription:
    """Receives, checks and counts messages of one type on one key, under a stated queue policy.

    Each payload is checked against the type's Zenoh encoding and decoded with
    :func:`shared.messages.decode`; a foreign or malformed payload is counted (``malformed`` in
    health) and logged, never raised into the service.  Gaps, reordering and latency are counted from
    the header stamps.

    Parameters
    ----------
    session, key, kind
        Zenoh session, key expression (may contain wildcards) and expected message type.
    handler
        Called with each decoded message.  With ``FIFO`` and ``RING`` it runs on a worker thread of
        this subscription; with ``INLINE`` on Zenoh's thread.  If None (``FIFO``/``RING`` only), the
        service pulls messages with :meth:`poll` or :meth:`latest`.
    policy
        See :class:`QueuePolicy`.
    capacity
        Queue length for ``FIFO`` and ``RING``.
    stats
        Where counts go; a private one if None.
    log
        Logger for refused payloads and gaps (rate-limited).
    service_stats
        Where handler exceptions are counted (``handler_errors``).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        kind: Any,
        handler: Callable[[Any], None] | None = None,
        *,
        policy: QueuePolicy = QueuePolicy.FIFO,
        capacity: int = 1024,
        stats: StreamStats | None = None,
        log: logging.Logger | None = None,
        service_stats: ServiceStats | None = None,
    ) -> None:
        self.kind = messages.message_type(kind)
        self.key = key
        self.policy = QueuePolicy(policy)
        if capacity < 1:
            raise ConfigError(f"subscriber capacity on {key} must be at least 1, got {capacity}")
        if self.policy is QueuePolicy.INLINE and handler is None:
            raise ValueError(f"an INLINE subscriber on {key} needs a handler")
        self.handler = handler
        self.stats = stats or StreamStats(key, self.kind.DESCRIPTOR.full_name, "subscribed", self.policy.value)
        self.log = log or logging.getLogger("neurogaze.bus")
        self._service_stats = service_stats
        self._encoding = message_encoding(self.kind)
        self._count_samples = _samples_counter(self.kind)
        self._worker: threading.Thread | None = None
        self._gap_logs = 0
        self._bad_logs = 0
        try:
            if self.policy is QueuePolicy.INLINE:
                # indirect=False: zenoh-python otherwise hands every sample to a Python thread of
                # its own (one thread wake-up per message); here the handler runs on the network
                # thread that read the sample.
                self._sub = session.declare_subscriber(
                    key, zenoh.handlers.Callback(self._on_inline, indirect=False))
                self._handler = None
            else:
                channel = (zenoh.handlers.FifoChannel(capacity) if self.policy is QueuePolicy.FIFO
                           else zenoh.handlers.RingChannel(capacity))
                self._sub = session.declare_subscriber(key, channel)
                # Receive through the handler object: the subscriber itself stays free for undeclare
                # while a worker is blocked in recv() (pyo3 refuses to borrow it twice).
                self._handler = self._sub.handler
        except Exception as exc:
            raise BusError(f"cannot declare a subscriber on {key!r}: {exc}") from None
        if handler is not None and self.policy is not QueuePolicy.INLINE:
            self._worker = threading.Thread(target=self._run, name=f"sub {key}", daemon=True)
            self._worker.start()

    # --- receiving ---------------------------------------------------------------------------------

    def _accept(self, sample: Any, now: int) -> Any | None:
        """Decode and count one sample received at ``now`` (ns); None if it was refused."""
        encoding = sample.encoding
        if encoding != self._encoding and encoding not in _UNLABELLED:
            self._refuse(
                f"expected {self.kind.DESCRIPTOR.full_name} (encoding {self._encoding}), got encoding "
                f"{encoding}", str(sample.key_expr)
            )
            return None
        try:
            msg = messages.decode(self.kind, sample.payload.to_bytes(), key=str(sample.key_expr))
        except MessageError as exc:
            self._refuse(str(exc), str(sample.key_expr))
            return None
        h = msg.header
        missed = self.stats.on_received(
            h.publisher_id, h.seq, h.sample_index, h.acq_time_ns, h.send_time_ns, now, self._count_samples(msg)
        )
        if missed and self.policy is not QueuePolicy.RING:
            self._gap_logs += 1
            if self._gap_logs <= 10 or self._gap_logs % 1000 == 0:
                self.log.warning("gap", extra={"key": self.key, "missing": missed, "seq": h.seq,
                                               "lost_total": self.stats.sequence.lost})
        return msg

    def _refuse(self, reason: str, key: str) -> None:
        self.stats.on_malformed()
        self._bad_logs += 1
        if self._bad_logs <= 10 or self._bad_logs % 1000 == 0:
            self.log.error("refused payload", extra={"key": key, "reason": reason,
                                                     "malformed_total": self.stats.malformed})

    def _call(self, msg: Any, received_ns: int) -> None:
        try:
            self.handler(msg)  # type: ignore[misc]
        except Exception:
            if self._service_stats is not None:
                self._service_stats.count("handler_errors")
            self.log.exception("handler failed", extra={"key": self.key})
        # Receipt to the handler's return: this service's own share of a hop-by-hop latency.
        self.stats.on_handled(received_ns, time.time_ns() - received_ns)

    def _on_inline(self, sample: Any) -> None:
        now = time.time_ns()
        if not getattr(_kept, "kept", False):
            _keep_thread_state()
        msg = self._accept(sample, now)
        if msg is not None:
            self._call(msg, now)

    def _run(self) -> None:
        handler = self._handler
        while True:
            try:
                sample = handler.recv()
            except Exception:  # the channel closed: the subscriber was undeclared
                return
            now = time.time_ns()
            msg = self._accept(sample, now)
            if msg is not None:
                self._call(msg, now)

    def poll(self) -> Any | None:
        """The next queued message, or None if none is queued (for subscriptions without a handler)."""
        if self._handler is None or self._worker is not None:
            raise ValueError(f"poll() is for FIFO/RING subscriptions without a handler ({self.key})")
        while True:
            sample = self._handler.try_recv()
            if sample is None:
                return None
            msg = self._accept(sample, time.time_ns())
            if msg is not None:
                return msg

    def latest(self) -> Any | None:
        """Drain the queue and return the newest valid message, or None if nothing was queued."""
        newest = None
        while True:
            msg = self.poll()
            if msg is None:
                return newest
            newest = msg

    def close(self, timeout: float = 5.0) -> bool:
        """Undeclare; a FIFO worker first handles what is already queued.  True if it stopped in time."""
        sub, self._sub = getattr(self, "_sub", None), None
        if sub is not None:
            try:
                sub.undeclare()
            except Exception:  # session already closed
                pass
        if self._worker is not None:
            self._worker.join(timeout)
            return not self._worker.is_alive()
        return True
