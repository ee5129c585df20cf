"""Service bodies run inside the test process on a real Zenoh session over loopback (issue 17, item 3).

The test opens its own peer session (:class:`Bus`, listening on ``tcp/127.0.0.1:<free port>``); the
service under test is a real :class:`shared.service.Service` in peer mode that connects to it and
listens on a loopback port of its own, and its ``run(svc, args)`` body runs in a thread
(:func:`running`).  Nothing of Zenoh is mocked: the test publishes and subscribes on the bus, and
waits for what the service does with :class:`threading.Condition` and timeouts, never with sleeps:
messages it receives (:class:`Collector`), the service's own log lines (:class:`LogEvents`), and its
health reply (:func:`shared.service.query_health`), which the service computes only after it has
handled every message the bus delivered before the query (see :func:`health_after`).

What running a service in a test process changes for the process, undone on the way out:
``Service.start`` sets the GIL switch interval (``[service] gil_switch_interval_s``) and
``Service.run`` calls ``gc.freeze()``.  ``[service] zenoh_runtime`` is set to ``""`` so that the
service does not put ``ZENOH_RUNTIME`` into this process's environment (the bus session is opened
first, so Zenoh's runtime is built before the service starts in any case).
"""

from __future__ import annotations

import argparse
import gc
import logging
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import zenoh

from shared import messages
from shared.service import BusError, Publisher, Service, ZenohSettings, load_config, open_session, query_health, wait_for_service
from tests.helpers import free_port

__all__ = ["Bus", "Collector", "LogEvents", "Running", "running", "health_after", "counters"]

#: Seconds any single wait of these tests may take before it fails (generous: a loaded CI machine).
TIMEOUT_S = 20.0


class Collector:
    """Every message of one type received on one key, in order of arrival, with waits on them."""

    def __init__(self, kind: Any) -> None:
        self.kind = messages.message_type(kind)
        self.messages: list[Any] = []
        self.errors: list[str] = []
        self._cond = threading.Condition()

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            msg = messages.decode(self.kind, sample.payload.to_bytes(), key=str(sample.key_expr))
        except messages.MessageError as exc:  # kept, and failed on by the test that reads them
            with self._cond:
                self.errors.append(str(exc))
                self._cond.notify_all()
            return
        with self._cond:
            self.messages.append(msg)
            self._cond.notify_all()

    def wait_for(self, done: Callable[[list[Any]], bool], timeout: float = TIMEOUT_S, what: str = "") -> list[Any]:
        """A copy of the messages once ``done(messages)`` holds; AssertionError after ``timeout``."""
        with self._cond:
            if not self._cond.wait_for(lambda: bool(self.errors) or done(self.messages), timeout):
                raise AssertionError(f"timed out after {timeout:g} s waiting for {what or 'messages'}; "
                                     f"have {len(self.messages)}")
            assert not self.errors, self.errors
            return list(self.messages)

    def wait_count(self, n: int, timeout: float = TIMEOUT_S) -> list[Any]:
        """A copy of the messages once at least ``n`` have come."""
        return self.wait_for(lambda got: len(got) >= n, timeout, f"{n} {self.kind.DESCRIPTOR.name} messages")

    def paced(self, blocks: Any, put: Callable[[int, int], None], ahead: int = 64) -> None:
        """``put(lo, hi)`` for each ``(lo, hi)`` row range of ``blocks``, keeping at most about
        ``ahead`` rows in flight: each put waits until all but ``ahead`` rows of the ranges put
        before it have come back here (one message per row).  Every put of these services blocks
        when the link is full, and the test and the service share one process, one GIL and one
        Zenoh runtime: an unpaced burst of 1,500 messages was seen crawling at ~40 a second there
        on a loaded machine."""
        with self._cond:
            base = len(self.messages)
        sent = 0
        for lo, hi in blocks:
            if sent > ahead:
                self.wait_count(base + sent - ahead)
            put(lo, hi)
            sent += hi - lo

    def snapshot(self) -> list[Any]:
        with self._cond:
            return list(self.messages)


class Bus:
    """The test's own Zenoh peer session, listening on a loopback port the service connects to."""

    def __init__(self, site: str = "lab1") -> None:
        self.site = site
        for attempt in range(3):  # the free port may be taken by another process before Zenoh binds it
            self.endpoint = f"tcp/127.0.0.1:{free_port()}"
            try:
                self.session = open_session(ZenohSettings(mode="peer", listen=(self.endpoint,)))
                break
            except BusError:
                if attempt == 2:
                    raise
        self._entities: list[Any] = []
        self._publishers: list[Publisher] = []

    def publisher(self, key: str, kind: Any) -> Publisher:
        """A lossless publisher (the services' own kind: reliable, blocking, stamped headers)."""
        pub = Publisher(self.session, key, kind)
        self._publishers.append(pub)
        return pub

    def collect(self, key: str, kind: Any) -> Collector:
        collector = Collector(kind)
        self._entities.append(self.session.declare_subscriber(key, collector.on_sample))
        return collector

    def answer(self, key: str, reply: Callable[[], bytes], kind: Any) -> None:
        """Declare a queryable on ``key`` replying with ``reply()`` (encoded ``kind``)."""
        from shared.service import message_encoding

        encoding = message_encoding(kind)

        def on_query(query: zenoh.Query) -> None:
            query.reply(key, reply(), encoding=encoding)

        self._entities.append(self.session.declare_queryable(key, on_query))

    def close(self) -> None:
        for pub in self._publishers:
            pub.close()
        for entity in self._entities:
            try:
                entity.undeclare()
            except Exception:  # gone with the session
                pass
        self.session.close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class LogEvents(logging.Handler):
    """The service's log records, with a wait for an event (the log message) and its fields."""

    def __init__(self) -> None:
        super().__init__(level=logging.DEBUG)
        self.records: list[logging.LogRecord] = []
        self._cond = threading.Condition()

    def emit(self, record: logging.LogRecord) -> None:
        with self._cond:
            self.records.append(record)
            self._cond.notify_all()

    def named(self, event: str) -> list[logging.LogRecord]:
        with self._cond:
            return [r for r in self.records if r.getMessage() == event]

    def wait(self, event: str, count: int = 1, timeout: float = TIMEOUT_S) -> list[logging.LogRecord]:
        """The records of ``event`` once there are at least ``count``; AssertionError after ``timeout``."""
        with self._cond:
            if not self._cond.wait_for(lambda: len([r for r in self.records if r.getMessage() == event]) >= count,
                                       timeout):
                seen = sorted({r.getMessage() for r in self.records})
                raise AssertionError(f"no {count} log event(s) {event!r} after {timeout:g} s; saw {seen}")
            return [r for r in self.records if r.getMessage() == event]


class Running:
    """A service body running in a thread of this process: its :class:`Service`, logs and exit code."""

    def __init__(self, svc: Service, log: LogEvents, bus: Bus) -> None:
        self.svc = svc
        self.log = log
        self.bus = bus
        self.code: int | None = None
        self.error: BaseException | None = None

    def health(self) -> Any:
        return health_after(self)


def health_after(service: Running) -> Any:
    """The service's :class:`Health`, asked over the bus.

    The query travels on the same link as everything the bus published before it, and the service
    reads that link in order, so its reply counts every message published before this call (and
    the inline handlers of those messages have returned).
    """
    return query_health(service.bus.session, service.bus.site, service.svc.name, timeout=TIMEOUT_S)


def counters(health: Any) -> dict[str, float]:
    return {c.name: c.value for c in health.counters}


@contextmanager
def running(
    name: str,
    body: Callable[[Service, argparse.Namespace], int | None],
    bus: Bus,
    settings: dict[str, Any] | None = None,
    args: argparse.Namespace | None = None,
) -> Iterator[Running]:
    """Start service ``name`` (peer, connected to ``bus``, listening on loopback), run ``body`` in a
    thread, and yield once its liveliness token is seen; on the way out stop it, join the thread,
    close it and restore what it changed in this process.  A body that raised fails the test."""
    overrides = {
        "site": bus.site,
        "zenoh.mode": "peer",
        "zenoh.connect": [bus.endpoint],
        "zenoh.listen": ["tcp/127.0.0.1:0"],  # a loopback port of the kernel's choosing
        "service.zenoh_runtime": "",
        **(settings or {}),
    }
    config = load_config(overrides=overrides, environ={})
    switch_interval = sys.getswitchinterval()
    svc = Service(name, config, handle_signals=False)
    log = LogEvents()
    svc.log.addHandler(log)
    svc.log.setLevel(logging.INFO)
    state = Running(svc, log, bus)

    def target() -> None:
        try:
            state.code = body(svc, args if args is not None else argparse.Namespace())
        except BaseException as exc:  # re-raised in the test's thread below
            state.error = exc
            svc.stop()

    thread = threading.Thread(target=target, name=f"service {name}", daemon=True)
    try:
        svc.start()
        thread.start()
        wait_for_service(bus.session, bus.site, name, TIMEOUT_S)
        yield state
    finally:
        svc.stop()
        thread.join(TIMEOUT_S)
        alive = thread.is_alive()
        svc.close()
        svc.log.removeHandler(log)
        gc.unfreeze()
        sys.setswitchinterval(switch_interval)
        assert not alive, f"the {name} body did not return within {TIMEOUT_S:g} s of svc.stop()"
        if state.error is not None:
            raise state.error
    assert state.code in (0, None), f"the {name} body returned {state.code}"


def two_models() -> tuple[Any, Any]:
    """Two models (orders 2 and 3) fitted on the same two 12 s recordings of the test subject
    (seeds 1 and 2, :func:`tests.recordings.make_recording`), for a hot-swap between them."""
    from shared.dsp import interpolate_positions
    from shared.pipeline import PipelineConfig, fit_model
    from tests.recordings import make_recording

    recs = []
    for seed in (1, 2):
        X, labels, tt, tracked = make_recording(seed, seconds=12.0, rate=500)
        recs.append((X, interpolate_positions(tt, tracked, X.shape[0])))
    return fit_model(recs, labels, PipelineConfig(order=2)), fit_model(recs, labels, PipelineConfig(order=3))
