"""Loss, reordering and latency of streams, counted from the stamps every message carries.

Pure bookkeeping (no Zenoh): a service's publishers and subscribers feed a :class:`StreamStats` per
stream; the health queryable reads :meth:`ServiceStats.snapshot`.  The locks are there because the
receiving thread updates while a Zenoh thread answers a health query; uncontended, they cost tens of
nanoseconds per message.
"""

from __future__ import annotations

import threading
import time
from array import array
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "SequenceTracker",
    "LatencyWindow",
    "StreamSnapshot",
    "StreamStats",
    "ServiceStats",
]


class _PublisherState:
    __slots__ = ("next_seq", "missing")

    def __init__(self, next_seq: int) -> None:
        self.next_seq = next_seq
        self.missing: set[int] = set()


class SequenceTracker:
    """Counts gaps, late (reordered) arrivals, duplicates and publisher restarts by sequence number.

    Each publisher instance stamps ``header.publisher_id`` (random) and ``header.seq`` (0, 1, 2, ...).
    A sequence number above the next expected one opens a gap (``lost`` grows by its width); a
    missing number that turns up later moves from ``lost`` to ``reordered``; a number seen before is a
    duplicate.  The first message of a publisher sets the expectation (a late subscriber does not
    count what it missed before joining); a new ``publisher_id`` after another one is a restart.

    Parameters
    ----------
    max_missing
        How many missing numbers are remembered per publisher to recognise late arrivals; gaps
        wider than this still count as lost, but their late arrivals count as duplicates.
    max_publishers
        Publisher instances remembered (oldest forgotten first).
    """

    def __init__(self, max_missing: int = 65536, max_publishers: int = 16) -> None:
        self.max_missing = max_missing
        self.max_publishers = max_publishers
        self.received = 0
        self.lost = 0
        self.reordered = 0
        self.duplicates = 0
        self.restarts = 0
        self._publishers: OrderedDict[int, _PublisherState] = OrderedDict()
        self._current: int | None = None
        self._state: _PublisherState | None = None

    def observe(self, publisher_id: int, seq: int) -> int:
        """Account for one message; returns how many messages this one revealed as missing (>= 0)."""
        self.received += 1
        state = self._state
        if publisher_id != self._current:
            state = self._switch(publisher_id, seq)
        assert state is not None
        expected = state.next_seq
        if seq == expected:  # the common case, first
            state.next_seq = seq + 1
            return 0
        if seq > expected:
            width = seq - expected
            self.lost += width
            if len(state.missing) + width <= self.max_missing:
                state.missing.update(range(expected, seq))
            state.next_seq = seq + 1
            return width
        if seq in state.missing:
            state.missing.discard(seq)
            self.lost -= 1
            self.reordered += 1
        else:
            self.duplicates += 1
        return 0

    def _switch(self, publisher_id: int, seq: int) -> _PublisherState:
        state = self._publishers.get(publisher_id)
        if state is None:
            if self._publishers:
                self.restarts += 1
            state = _PublisherState(seq)
            self._publishers[publisher_id] = state
            while len(self._publishers) > self.max_publishers:
                self._publishers.popitem(last=False)
        else:
            self._publishers.move_to_end(publisher_id)
        self._current = publisher_id
        self._state = state
        return state


class LatencyWindow:
    """The last ``capacity`` (event time, latency) pairs, for percentiles and rate over a recent window.

    Parameters
    ----------
    capacity
        Number of recent events kept (4096 is about 8 s at 500 Hz).
    """

    def __init__(self, capacity: int = 4096) -> None:
        if capacity < 2:
            raise ValueError(f"latency window capacity must be at least 2, got {capacity}")
        self.capacity = capacity
        # Flat int64 buffers, not lists: a list keeps one int object per entry alive and Python's
        # garbage collector walks every entry of it at each full collection.  With windows sized to
        # a 10-minute run (300,000 entries, several per stream) those collections stalled every
        # service for tens of milliseconds and the chain's median latency went from 1.2-1.4 ms to
        # 3-3.5 ms.  An item set costs ~40 ns more than a list's; the arrays are viewed by numpy
        # only for a report.
        self._times = array("q", bytes(8 * capacity))
        self._latency = array("q", bytes(8 * capacity))
        self._count = 0

    def add(self, time_ns: int, latency_ns: int) -> None:
        """Record one event at ``time_ns`` (receiver clock) with ``latency_ns``."""
        i = self._count % self.capacity
        self._times[i] = time_ns
        self._latency[i] = latency_ns
        self._count += 1

    def __len__(self) -> int:
        return min(self._count, self.capacity)

    def percentiles_ms(self, qs: tuple[float, ...] = (50.0, 99.0, 100.0)) -> tuple[float, ...]:
        """Percentiles of the window's latencies in milliseconds (NaN when empty)."""
        n = len(self)
        if n == 0:
            return tuple(float("nan") for _ in qs)
        values = np.percentile(np.frombuffer(self._latency, dtype=np.int64, count=n), qs) / 1e6
        return tuple(float(v) for v in values)

    def rate_hz(self) -> float:
        """Events per second over the window (0 with fewer than two events)."""
        n = len(self)
        if n < 2:
            return 0.0
        times = np.frombuffer(self._times, dtype=np.int64, count=n)
        span = int(times.max()) - int(times.min())
        return (n - 1) / (span / 1e9) if span > 0 else 0.0


@dataclass(frozen=True)
class StreamSnapshot:
    """Counts and latency figures of one stream at one moment (what health reports)."""

    key: str
    message_type: str
    direction: str  # "published" | "subscribed"
    policy: str
    messages: int
    samples: int
    lost: int
    reordered: int
    duplicates: int
    restarts: int
    malformed: int
    skipped_samples: int
    rate_hz: float
    latency_p50_ms: float
    latency_p99_ms: float
    latency_max_ms: float
    acq_latency_p50_ms: float
    acq_latency_p99_ms: float
    handler_p50_ms: float
    handler_p99_ms: float
    superseded: int = 0


class StreamStats:
    """Everything one service knows about one stream it publishes or subscribes.

    Parameters
    ----------
    key, message_type
        Key expression and full protobuf type name of the stream.
    direction
        ``"published"`` or ``"subscribed"``.
    policy
        The queue or congestion policy in force (``"block"``, ``"drop"``, ``"fifo"``, ``"ring"``,
        ``"inline"``), reported so a reader knows whether gaps were allowed.  Under ``"ring"``
        (newest only) a gap is a message that a newer one replaced before it was read: it is
        reported as ``superseded``, and ``lost`` stays 0.
    window
        Capacity of the latency windows.
    """

    def __init__(self, key: str, message_type: str, direction: str, policy: str, window: int = 4096) -> None:
        if direction not in ("published", "subscribed"):
            raise ValueError(f"direction must be 'published' or 'subscribed', got {direction!r}")
        self.key = key
        self.message_type = message_type
        self.direction = direction
        self.policy = policy
        self.sequence = SequenceTracker()
        self.hop = LatencyWindow(window)  # publisher send -> here
        self.acq = LatencyWindow(window)  # acquisition -> here
        self.handled = LatencyWindow(window)  # receipt -> the handler's return
        self.messages = 0
        self.samples = 0
        self.malformed = 0
        self.skipped_samples = 0
        self._next_sample: int | None = None
        self._lock = threading.Lock()

    def on_published(self, send_time_ns: int, n_samples: int = 1) -> None:
        """Count one published message (its send time feeds the rate)."""
        with self._lock:
            self.messages += 1
            self.samples += n_samples
            self.hop.add(send_time_ns, 0)

    def on_received(
        self,
        publisher_id: int,
        seq: int,
        sample_index: int,
        acq_time_ns: int,
        send_time_ns: int,
        now_ns: int,
        n_samples: int = 1,
    ) -> int:
        """Count one received message from its header stamps; returns the messages it revealed lost."""
        with self._lock:
            self.messages += 1
            self.samples += n_samples
            missed = self.sequence.observe(publisher_id, seq)
            if send_time_ns:
                self.hop.add(now_ns, now_ns - send_time_ns)
            if acq_time_ns:
                self.acq.add(now_ns, now_ns - acq_time_ns)
            expected = self._next_sample
            if expected is not None and sample_index > expected:
                self.skipped_samples += sample_index - expected
            if expected is None or sample_index >= expected:
                self._next_sample = sample_index + n_samples
            return missed

    def on_handled(self, received_ns: int, duration_ns: int) -> None:
        """Count the time the service's handler took over one message received at ``received_ns``."""
        with self._lock:
            self.handled.add(received_ns, duration_ns)

    def on_malformed(self) -> None:
        """Count one payload refused on this stream."""
        with self._lock:
            self.malformed += 1

    def snapshot(self) -> StreamSnapshot:
        """A consistent copy of the counts and the window's figures."""
        with self._lock:
            p50, p99, pmax = self.hop.percentiles_ms()
            a50, a99 = self.acq.percentiles_ms((50.0, 99.0))
            h50, h99 = self.handled.percentiles_ms((50.0, 99.0))
            seq = self.sequence
            newest_only = self.policy == "ring"
            return StreamSnapshot(
                key=self.key,
                message_type=self.message_type,
                direction=self.direction,
                policy=self.policy,
                messages=self.messages,
                samples=self.samples,
                lost=0 if newest_only else seq.lost,
                superseded=seq.lost if newest_only else 0,
                reordered=seq.reordered,
                duplicates=seq.duplicates,
                restarts=seq.restarts,
                malformed=self.malformed,
                skipped_samples=self.skipped_samples,
                rate_hz=self.hop.rate_hz(),
                latency_p50_ms=p50 if self.direction == "subscribed" else float("nan"),
                latency_p99_ms=p99 if self.direction == "subscribed" else float("nan"),
                latency_max_ms=pmax if self.direction == "subscribed" else float("nan"),
                acq_latency_p50_ms=a50,
                acq_latency_p99_ms=a99,
                handler_p50_ms=h50,
                handler_p99_ms=h99,
            )


@dataclass
class ServiceStats:
    """What a service reports in its health: its streams, its own counters and its model version.

    Services update ``counters`` (``stats.count("models_loaded")``) and ``model_version`` freely; the
    shell adds one :class:`StreamStats` per publisher and subscriber.
    """

    service: str
    started_ns: int = field(default_factory=time.time_ns)
    model_version: str = ""
    streams: dict[tuple[str, str], StreamStats] = field(default_factory=dict)
    counters: dict[str, float] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def stream(
        self, key: str, message_type: str, direction: str, policy: str, window: int = 4096
    ) -> StreamStats:
        """The :class:`StreamStats` of ``(direction, key)``, created on first use."""
        with self._lock:
            existing = self.streams.get((direction, key))
            if existing is None:
                existing = StreamStats(key, message_type, direction, policy, window)
                self.streams[(direction, key)] = existing
            return existing

    def count(self, name: str, increment: float = 1.0) -> None:
        """Add ``increment`` to the service counter ``name``."""
        with self._lock:
            self.counters[name] = self.counters.get(name, 0.0) + increment

    def set(self, name: str, value: float) -> None:
        """Set the service counter ``name`` to ``value``."""
        with self._lock:
            self.counters[name] = float(value)

    def snapshot(self) -> tuple[list[StreamSnapshot], dict[str, float]]:
        """Snapshots of every stream, and a copy of the counters."""
        with self._lock:
            streams = list(self.streams.values())
            counters = dict(self.counters)
        return [s.snapshot() for s in streams], counters
