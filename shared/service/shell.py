"""The thin shell every neurogaze service runs in: config, Zenoh session, discovery, health, shutdown.

A service is a short loop around library code::

    from shared import keys, messages
    from shared.service import QueuePolicy, Service, service_main

    def run(svc: Service, args) -> None:
        out = svc.publisher(keys.decoder_position(svc.site), messages.DecodedPosition)
        def on_features(msg):                     # runs on the subscription's worker thread
            out.put(decode_one(msg))
        svc.subscribe(keys.features(svc.site), messages.Features, on_features, policy=QueuePolicy.FIFO)
        svc.run()                                 # ready (liveliness token), then wait for SIGINT/SIGTERM

    if __name__ == "__main__":
        raise SystemExit(service_main("decoder", run))

:class:`Service` opens the session from the ``[zenoh]`` settings, declares the health queryable
``neurogaze/<site>/@svc/<name>/health`` at once and the liveliness token ``.../alive`` in
:meth:`Service.ready`, after the service's own declarations (so a peer that saw the token can query
and publish without racing the routes).  SIGINT and SIGTERM set :attr:`Service.stopping`; leaving the
``with`` block (or :meth:`Service.close`) undeclares everything, lets FIFO workers drain, and closes
the Zenoh session (a process that exits with an open session was seen to hang here).
"""

from __future__ import annotations

import argparse
import gc
import logging
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from types import FrameType
from typing import Any

import zenoh

import shared
from shared import keys, messages
from shared.realtime import HINT, request_fifo
from shared.service.bus import BusError, Publisher, QueuePolicy, Subscription, ZenohSettings, message_encoding, open_session
from shared.service.config import Config, ConfigError, add_config_arguments, config_from_args, load_config
from shared.service.logs import service_logger
from shared.service.stats import ServiceStats, StreamSnapshot

__all__ = ["Service", "health_message", "service_parser", "service_main", "run_service", "exit_after_threads"]

_DIRECTIONS = {"published": messages.Direction.PUBLISHED, "subscribed": messages.Direction.SUBSCRIBED}


def _nan_to_zero(value: float) -> float:
    return 0.0 if value != value else value  # protobuf has no NaN convention for "no data yet"


def _stream_health(snap: StreamSnapshot) -> Any:
    return messages.StreamHealth(
        key=snap.key,
        direction=_DIRECTIONS[snap.direction],
        message_type=snap.message_type,
        policy=snap.policy,
        messages=snap.messages,
        samples=snap.samples,
        lost=snap.lost,
        reordered=snap.reordered,
        duplicates=snap.duplicates,
        restarts=snap.restarts,
        malformed=snap.malformed,
        skipped_samples=snap.skipped_samples,
        rate_hz=snap.rate_hz,
        latency_p50_ms=_nan_to_zero(snap.latency_p50_ms),
        latency_p99_ms=_nan_to_zero(snap.latency_p99_ms),
        latency_max_ms=_nan_to_zero(snap.latency_max_ms),
        acq_latency_p50_ms=_nan_to_zero(snap.acq_latency_p50_ms),
        acq_latency_p99_ms=_nan_to_zero(snap.acq_latency_p99_ms),
        handler_p50_ms=_nan_to_zero(snap.handler_p50_ms),
        handler_p99_ms=_nan_to_zero(snap.handler_p99_ms),
        superseded=snap.superseded,
    )


def health_message(stats: ServiceStats, *, state: int, host: str, pid: int, zenoh_id: str, mode: str) -> Any:
    """The :class:`Health` message for ``stats`` (header stamps left to the caller)."""
    snaps, counters = stats.snapshot()
    health = messages.Health(
        service=stats.service,
        host=host,
        pid=pid,
        state=state,
        uptime_s=(time.time_ns() - stats.started_ns) / 1e9,
        model_version=stats.model_version,
        zenoh_id=zenoh_id,
        mode=mode,
        software_version=shared.__version__,
    )
    health.streams.extend(_stream_health(s) for s in snaps)
    health.counters.extend(messages.Counter(name=k, value=v) for k, v in sorted(counters.items()))
    return health


class Service:
    """One running neurogaze service: its config, Zenoh session, publishers, subscribers and health.

    Parameters
    ----------
    name
        Service name, one key chunk (``"decoder"``); several instances need distinct names.
    config
        Resolved configuration; :func:`load_config` (defaults + environment) if None.
    zenoh_section
        Configuration section with the Zenoh settings (``"zenoh"``; the router uses its own).
    handle_signals
        Install SIGINT/SIGTERM handlers that set :attr:`stopping` (main thread only).
    mode
        Force the Zenoh mode regardless of the configuration (the router forces ``"router"``).

    Attributes
    ----------
    stats : ServiceStats
        Update ``stats.model_version`` and ``stats.count(...)``; they appear in health.
    stopping : threading.Event
        Set by SIGINT/SIGTERM or :meth:`stop`; loops check it.
    log : logging.Logger
        JSON-lines logger of this service.
    """

    def __init__(
        self,
        name: str,
        config: Config | None = None,
        *,
        zenoh_section: str = "zenoh",
        handle_signals: bool = True,
        mode: str | None = None,
    ) -> None:
        self.name = keys.check_service(name)
        self.config = config if config is not None else load_config()
        self.site = keys.check_site(self.config.site)
        settings = ZenohSettings.from_config(self.config, zenoh_section)
        if mode is not None:
            settings = ZenohSettings(**{**settings.__dict__, "mode": mode})
        self.settings = settings
        svc = self.config.section("service")
        self._window = int(svc["health_window"])
        self._fifo_capacity = int(svc["fifo_capacity"])
        self._ring_capacity = int(svc["ring_capacity"])
        self._shutdown_timeout = float(svc["shutdown_timeout_s"])
        self.log = service_logger(self.name, self.config.section("log")["level"])
        self.stats = ServiceStats(self.name)
        self.stopping = threading.Event()
        self.session: zenoh.Session | None = None
        self._handle_signals = handle_signals
        self._previous_handlers: dict[int, Any] = {}
        self._publishers: list[Publisher] = []
        self._subscriptions: list[Subscription] = []
        self._queryable: Any = None
        self._token: Any = None
        self._state = messages.ServiceState.STARTING
        self._health_seq = 0
        self._health_lock = threading.Lock()
        self._health_id = int.from_bytes(os.urandom(8), "little") or 1
        self._host = socket.gethostname()
        self._closed = False

    # --- life cycle --------------------------------------------------------------------------------

    def start(self) -> Service:
        """Install signal handlers, open the Zenoh session, declare the health queryable."""
        if self.session is not None:
            return self
        # A thread woken by Zenoh (a FIFO worker, an inline callback) waits for the GIL up to the
        # switch interval, 5 ms by default: longer than the whole 2 ms sample period.  0.5 ms keeps a
        # hop's wake-up short at a small cost in throughput ([service] gil_switch_interval_s).
        sys.setswitchinterval(float(self.config.section("service")["gil_switch_interval_s"]))
        runtime = str(self.config.section("service")["zenoh_runtime"])
        # Not for a router: its reading threads forward every link's traffic, and one blocked on a
        # congested link (reliable + block) must not stop it reading the others.
        if runtime and "ZENOH_RUNTIME" not in os.environ and self.settings.mode != "router":
            # Read by Zenoh when it first builds its runtime in this process (the first session).
            os.environ["ZENOH_RUNTIME"] = runtime
        self._request_realtime(int(self.config.section("service")["realtime_priority"]))
        if self._handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous_handlers[sig] = signal.signal(sig, self._on_signal)
        try:
            self.session = open_session(self.settings)
        except BaseException:
            self.close()  # restores the signal handlers
            raise
        health_key = keys.service_health(self.site, self.name)
        try:
            self._queryable = self.session.declare_queryable(health_key, self._on_health_query)
        except Exception as exc:
            self.close()
            raise BusError(f"cannot declare the health queryable {health_key}: {exc}") from None
        self.log.info("started", extra={"pid": os.getpid(), "mode": self.settings.mode,
                                        "connect": list(self.settings.connect),
                                        "listen": list(self.settings.listen),
                                        "zenoh_id": str(self.session.zid())})
        return self

    def _request_realtime(self, priority: int) -> None:
        """``SCHED_FIFO`` at ``priority`` for this thread, before Zenoh starts its own threads (they,
        and every thread started later, inherit it); 0 leaves the ordinary scheduler."""
        if priority <= 0:
            return
        refused = request_fifo(priority)
        if refused is not None:
            self.log.warning("real-time scheduling refused: running under the ordinary scheduler", extra={
                "priority": priority, "error": refused, "hint": HINT})
            return
        self.log.info("real-time scheduling", extra={"policy": "SCHED_FIFO", "priority": priority})

    def __enter__(self) -> Service:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        if not self.stopping.is_set():
            self.log.info("signal", extra={"signal": signal.Signals(signum).name})
        # Not stopping.set() here: Python runs this handler in the main thread between two bytecodes,
        # possibly inside stopping.wait(), while that thread holds the event's (non-reentrant) lock,
        # and set() would wait for that lock forever.  Seen once in the fault lab: a witness waiting
        # in 50 ms slices logged "signal" and then did nothing until it was killed 20 s later.
        threading.Thread(target=self.stopping.set, name="stop on signal", daemon=True).start()

    def stop(self) -> None:
        """Ask the service to stop (what SIGINT/SIGTERM do)."""
        self.stopping.set()

    def ready(self) -> None:
        """Declare the liveliness token: the service's publishers and subscribers are in place."""
        if self._token is not None:
            return
        session = self._require_session()
        alive = keys.service_alive(self.site, self.name)
        self._token = session.liveliness().declare_token(alive)
        self._state = messages.ServiceState.RUNNING
        self.log.info("ready", extra={"token": alive, "listen": list(self.settings.listen)})

    def run(self, loop: Callable[[], None] | None = None) -> int:
        """:meth:`ready`, then run ``loop()`` (it should return once :attr:`stopping` is set) or, with no
        loop, wait for SIGINT/SIGTERM.  Returns the exit code, 0."""
        self.ready()
        # Everything built so far (imported modules, the model, the physics) lives as long as the
        # service: keep it out of the cyclic collector's full passes, which walked ~94,000 such
        # objects in 16-22 ms here, a stall of ten samples on the real-time path.  Here, not in
        # ready(): a process that hosts services of its own (a test) keeps its collector whole.
        gc.freeze()
        if loop is not None:
            loop()
        else:
            self.wait_stopped()
        return 0

    def wait_stopped(self) -> None:
        """Block until :attr:`stopping` is set, in half-second slices.  Python runs a signal's handler
        in the main thread, but the kernel may deliver the signal to any thread (one of Zenoh's),
        and then a main thread asleep in one long wait does not run it until the wait ends.  The
        likely cause of a router that logged no ``signal`` and ignored SIGTERM for the 20 s it was
        given, in 4 of 10 benchmark runs of the code that waited 3600 s at a time."""
        while not self.stopping.wait(0.5):
            pass

    def close(self) -> None:
        """Undeclare the token, publishers and subscribers (FIFO workers drain), close the session."""
        if self._closed:
            return
        self._closed = True
        self._state = messages.ServiceState.STOPPING
        self.stopping.set()
        if self._token is not None:
            self._undeclare(self._token)
            self._token = None
        deadline = time.monotonic() + self._shutdown_timeout
        for sub in self._subscriptions:
            if not sub.close(max(0.0, deadline - time.monotonic())):
                self.log.warning("subscriber did not stop in time", extra={"key": sub.key})
        for pub in self._publishers:
            pub.close()
        if self._queryable is not None:
            self._undeclare(self._queryable)
            self._queryable = None
        if self.session is not None:
            totals = {f"{s.direction} {s.key}": s.messages for s in self.stats.snapshot()[0]}
            try:
                self.session.close()
            except Exception as exc:
                self.log.warning("zenoh session close failed", extra={"error": str(exc)})
            self.session = None
            self.log.info("stopped", extra={"messages": totals})
        for sig, previous in self._previous_handlers.items():
            signal.signal(sig, previous)
        self._previous_handlers.clear()

    @staticmethod
    def _undeclare(entity: Any) -> None:
        try:
            entity.undeclare()
        except Exception:  # already gone with the session
            pass

    def _require_session(self) -> zenoh.Session:
        if self.session is None:
            raise BusError(f"service {self.name!r} is not started (use it in a with block or call start())")
        return self.session

    # --- bus ----------------------------------------------------------------------------------------

    def publisher(self, key: str, kind: Any, *, lossless: bool = True, express: bool = True) -> Publisher:
        """A :class:`Publisher` of ``kind`` on ``key``: RELIABLE + BLOCK unless ``lossless=False``
        (Zenoh's dropping defaults, for display-only topics).  Counted in health."""
        cls = messages.message_type(kind)
        stats = self.stats.stream(key, cls.DESCRIPTOR.full_name, "published",
                                  "block" if lossless else "drop", self._window)
        pub = Publisher(self._require_session(), key, cls, lossless=lossless, express=express, stats=stats)
        self._publishers.append(pub)
        return pub

    def subscribe(
        self,
        key: str,
        kind: Any,
        handler: Callable[[Any], None] | None = None,
        *,
        policy: QueuePolicy | str = QueuePolicy.FIFO,
        capacity: int | None = None,
    ) -> Subscription:
        """A :class:`Subscription` to ``kind`` on ``key`` under ``policy`` (see :class:`QueuePolicy`).

        ``capacity`` defaults to ``[service] fifo_capacity`` or ``ring_capacity``.  Declare
        subscriptions before :meth:`ready`, so that peers who see the token find them in place.
        """
        try:
            policy = QueuePolicy(policy)
        except ValueError:
            choices = ", ".join(p.value for p in QueuePolicy)
            raise ConfigError(f"queue policy for {key} must be one of {choices}, got {policy!r}") from None
        if capacity is None:
            capacity = self._ring_capacity if policy is QueuePolicy.RING else self._fifo_capacity
        cls = messages.message_type(kind)
        stats = self.stats.stream(key, cls.DESCRIPTOR.full_name, "subscribed", policy.value, self._window)
        sub = Subscription(self._require_session(), key, cls, handler, policy=policy, capacity=capacity,
                           stats=stats, log=self.log, service_stats=self.stats)
        self._subscriptions.append(sub)
        return sub

    def unsubscribe(self, sub: Subscription, timeout: float = 0.0) -> bool:
        """Undeclare ``sub`` (its stats stay in health); True if its worker stopped within ``timeout``.

        Not from ``sub``'s own handler, and not while holding a lock that handler takes: undeclaring
        may wait for a delivery in progress.
        """
        if sub in self._subscriptions:
            self._subscriptions.remove(sub)
        return sub.close(timeout)

    # --- health -------------------------------------------------------------------------------------

    def health(self) -> Any:
        """The current :class:`Health` message of this service."""
        session = self.session
        health = health_message(
            self.stats, state=self._state, host=self._host, pid=os.getpid(),
            zenoh_id=str(session.zid()) if session is not None else "", mode=self.settings.mode,
        )
        h = health.header
        with self._health_lock:  # queries may be answered on several Zenoh threads at once
            h.seq = self._health_seq
            self._health_seq += 1
        h.publisher_id = self._health_id
        h.send_time_ns = time.time_ns()
        return health

    def _on_health_query(self, query: zenoh.Query) -> None:
        try:
            payload = messages.encode(self.health())
            query.reply(keys.service_health(self.site, self.name), payload,
                        encoding=message_encoding(messages.Health))
        except Exception as exc:  # never let a health query take the service down
            self.log.error("health reply failed", extra={"error": str(exc)})


def exit_after_threads(code: int, log: logging.Logger, timeout_s: float = 10.0) -> None:
    """Wait up to ``timeout_s`` for the service's own threads to end; if one is still running, leave
    at once with ``code`` (``os._exit``) instead of returning to interpreter shutdown.

    A daemon thread still inside a Zenoh call (a put blocked on a link that is going away, say) when
    the interpreter finalises is stopped where it stands the moment it asks for the GIL back, and
    stopping a thread inside Rust frames aborts the whole process: exit status -6 after a clean
    session (seen once in CI, in acquisition stopped while its host's router stopped too).
    Everything of the service (files, the Zenoh session) is closed before this is called.
    """
    deadline = time.monotonic() + timeout_s
    current = threading.current_thread()
    for t in threading.enumerate():
        if t is current or isinstance(t, threading._DummyThread):  # foreign threads (Zenoh's own) are not ours to join
            continue
        t.join(max(0.0, deadline - time.monotonic()))
    lingering = [t.name for t in threading.enumerate()
                 if t is not current and t.is_alive() and not isinstance(t, threading._DummyThread)]
    if lingering:
        log.warning("threads still running at exit; leaving without interpreter shutdown",
                    extra={"threads": lingering, "code": code})
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        logging.shutdown()
        os._exit(code)


def service_parser(name: str, description: str | None = None) -> argparse.ArgumentParser:
    """An argument parser with the flags every service takes (see :func:`add_config_arguments`)."""
    parser = argparse.ArgumentParser(prog=f"python -m services.{name}", description=description)
    return add_config_arguments(parser)


def service_main(
    name: str,
    body: Callable[[Service, argparse.Namespace], int | None],
    argv: Sequence[str] | None = None,
    *,
    parser: argparse.ArgumentParser | None = None,
    overrides: Callable[[argparse.Namespace], dict[str, Any]] | None = None,
    mode: str | None = None,
    zenoh_section: str = "zenoh",
    check_config: Callable[[Config], None] | None = None,
) -> int:
    """Parse flags (``parser``, default :func:`service_parser`), then :func:`run_service`."""
    args = (parser or service_parser(name)).parse_args(argv)
    return run_service(name, body, args, overrides=overrides, mode=mode, zenoh_section=zenoh_section,
                       check_config=check_config)


def run_service(
    name: str,
    body: Callable[[Service, argparse.Namespace], int | None],
    args: argparse.Namespace,
    *,
    overrides: Callable[[argparse.Namespace], dict[str, Any]] | None = None,
    mode: str | None = None,
    zenoh_section: str = "zenoh",
    check: Callable[[argparse.Namespace], None] | None = None,
    name_of: Callable[[Config], str] | None = None,
    check_config: Callable[[Config], None] | None = None,
) -> int:
    """Build the config from parsed flags, run ``body(service, args)`` inside a started :class:`Service`.

    The one service shell: every service's ``main`` and the ``neurogaze`` sub-commands that run a
    service (``recorder``, ``trainer``, ``liveview``) come through here.  ``overrides(args)`` maps the
    service's own flags to dotted configuration keys (None: flag absent); ``check(args)`` may refuse
    flags with a :class:`ConfigError`; ``check_config(config)`` may refuse the resolved
    configuration the same way, before any Zenoh session opens; ``name_of(config)`` names the
    service from its configuration (default ``name``).

    Returns the exit code: ``body``'s (0 if it returns None), 2 with one line on stderr for a
    configuration or connection problem, 130 after a KeyboardInterrupt outside the service's handler.
    """
    try:
        if check is not None:
            check(args)
        config = config_from_args(args, overrides(args) if overrides else None)
        if check_config is not None:
            check_config(config)
        service_name = name_of(config) if name_of is not None else name
        with Service(service_name, config, mode=mode, zenoh_section=zenoh_section) as service:
            code = body(service, args)
        exit_after_threads(int(code or 0), service.log)
        return int(code or 0)
    except (ConfigError, BusError, keys.KeyExprError) as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


logging.getLogger("neurogaze").addHandler(logging.NullHandler())
