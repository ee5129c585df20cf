"""The service shell between real processes on localhost: discovery, health, shutdown, a router, no drops.

Every process is started through its real entry point (``python -m shared.service.probe``,
``python -m services.cli router``) on ports the test picks; the test waits on events (a JSON log line,
a liveliness token, a process exit), never on fixed sleeps.
"""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.helpers import LogProc, clean_env, free_port
import zenoh

from shared import keys, messages
from shared.service import (
    BusError,
    Publisher,
    ZenohSettings,
    live_services,
    open_session,
    query_health,
    wait_for_exit,
    wait_for_service,
)

ROOT = Path(__file__).resolve().parents[2]
SHUTDOWN_BOUND_S = 5.0


@pytest.fixture
def procs():
    started: list[LogProc] = []

    def start(*args: str, env: dict[str, str] | None = None) -> LogProc:
        proc = LogProc(list(args), clean_env(env))
        started.append(proc)
        return proc

    yield start
    for proc in started:
        proc.kill()


def probe(*args: str) -> list[str]:
    return ["-m", "shared.service.probe", *args]


def peer_session(port: int) -> zenoh.Session:
    return open_session(ZenohSettings(mode="peer", connect=(f"tcp/127.0.0.1:{port}",)))


def test_discovery_health_bad_payloads_and_sigterm(procs):
    port = free_port()
    site = "lab7"
    sub = procs(*probe("sub", "--listen", f"tcp/127.0.0.1:{port}"), env={"NEUROGAZE_SITE": site})
    sub.wait_for("ready")
    session = peer_session(port)
    try:
        wait_for_service(session, site, "probe-sub", timeout=20)  # NEUROGAZE_SITE reached the service
        assert "probe-sub" in live_services(session, site)
        health = query_health(session, site, "probe-sub")
        assert health.service == "probe-sub" and health.pid == sub.popen.pid
        assert health.state == messages.ServiceState.RUNNING and health.mode == "peer"
        data_key = keys.eeg_raw(site)
        streams = {s.key: s for s in health.streams}
        assert streams[data_key].policy == "fifo"
        assert streams[data_key].direction == messages.Direction.SUBSCRIBED

        # 100 good messages, one payload that is not protobuf, one of another type, one wrong label.
        pub = Publisher(session, data_key, messages.EegBlock)
        assert pub.wait_for_subscribers(10)
        for k in range(100):
            pub.put(messages.sample_block(messages.EegBlock, np.arange(32.0), sample_index=k,
                                          acq_time_ns=time.time_ns()))
        session.put(data_key, b"\xff\xfe not protobuf")
        session.put(data_key, messages.encode(messages.JointState(position_rad=[0.1, 0.2])))
        session.put(data_key, b"{}", encoding=zenoh.Encoding.APPLICATION_JSON)
        deadline = time.monotonic() + 20
        while True:  # repeated queries until the service has counted everything (bounded)
            eeg = {s.key: s for s in query_health(session, site, "probe-sub").streams}[data_key]
            if eeg.messages == 100 and eeg.malformed == 3 or time.monotonic() > deadline:
                break
            threading.Event().wait(0.05)
        assert (eeg.messages, eeg.malformed, eeg.lost, eeg.reordered) == (100, 3, 0, 0)
        assert 0 < eeg.latency_p50_ms <= eeg.acq_latency_p50_ms  # acquisition stamps precede sending
        refused = [line for line in sub.stderr if '"refused payload"' in line]
        assert len(refused) == 3 and "application/json" in refused[2]

        sub.popen.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        code, report = sub.finish(timeout=SHUTDOWN_BOUND_S + 10), sub.report()
        assert code == 0 and time.monotonic() - t0 < SHUTDOWN_BOUND_S
        assert report["received"] == 100 and report["malformed"] == 3
        assert wait_for_exit(session, site, "probe-sub", timeout=10)
        assert "probe-sub" not in live_services(session, site)
        with pytest.raises(BusError, match="no health from 'probe-sub'"):
            query_health(session, site, "probe-sub", timeout=0.5)
    finally:
        session.close()


def test_router_and_two_clients(procs):
    port = free_port()
    router = procs("-m", "services.cli", "router", "--listen", f"tcp/127.0.0.1:{port}")
    router.wait_for("ready")
    client = ["--mode", "client", "--connect", f"tcp/127.0.0.1:{port}"]
    sub = procs(*probe("sub", *client, "--key", "neurogaze/lab1/test/out"))
    sub.wait_for("ready")
    # pub -> relay -> sub, all three clients of the router
    relay = procs(*probe("relay", *client, "--key", "neurogaze/lab1/test/in", "--out-key",
                         "neurogaze/lab1/test/out", "--wait-for", "probe-sub"))
    relay.wait_for("ready")
    pub = procs(*probe("pub", *client, "--key", "neurogaze/lab1/test/in", "--count", "3000",
                       "--rate-hz", "0", "--wait-for", "probe-relay"))
    sub_code, sub_report = sub.finish(), sub.report()
    relay_code, relay_report = relay.finish(), relay.report()
    pub_code, pub_report = pub.finish(), pub.report()
    assert (sub_code, relay_code, pub_code) == (0, 0, 0)
    assert pub_report["sent"] == 3000 and relay_report["forwarded"] == 3000
    assert (sub_report["received"], sub_report["missing"], sub_report["lost"]) == (3000, 0, 0)
    # the relay kept the acquisition stamps: the chain's latency is at least the last hop's
    assert sub_report["acq_latency_p50_ms"] >= sub_report["latency_p50_ms"] > 0

    session = open_session(ZenohSettings(mode="client", connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        wait_for_service(session, "lab1", "router", timeout=10)
        assert query_health(session, "lab1", "router").mode == "router"
    finally:
        session.close()
    router.popen.send_signal(signal.SIGINT)
    t0 = time.monotonic()
    code = router.finish(timeout=SHUTDOWN_BOUND_S + 10)
    assert code == 0 and time.monotonic() - t0 < SHUTDOWN_BOUND_S


def _burst(procs, publisher: str, count: int, work_us: float, drain_s: float) -> dict[str, Any]:
    port = free_port()
    sub = procs(*probe("sub", "--listen", f"tcp/127.0.0.1:{port}", "--work-us", str(work_us),
                       "--set", f"service.health_window={count}", "--set", f"probe.drain_s={drain_s}"))
    sub.wait_for("ready")
    pub = procs(*probe("pub", "--connect", f"tcp/127.0.0.1:{port}", "--count", str(count), "--rate-hz", "0",
                       "--publisher", publisher, "--wait-for", "probe-sub"))
    sub_code, report = sub.finish(), sub.report()
    pub_code, pub_report = pub.finish(), pub.report()
    assert (sub_code, pub_code) == (0, 0) and pub_report["sent"] == count
    return report


def test_lossless_publisher_delivers_every_message_of_a_tight_loop(procs):
    """20,000 messages as fast as Python can put them, to a consumer slower than the producer."""
    count, work_us = 20_000, 20.0
    # The subscriber stops waiting for the tail after a quiet spell of drain_s: long for ours, whose
    # messages all come (a loaded machine can stall delivery for seconds), short for the default
    # publisher, whose dropped messages never do.
    ours = _burst(procs, "lossless", count, work_us, drain_s=30.0)
    default = _burst(procs, "default", count, work_us, drain_s=2.0)
    print(f"\ntight loop of {count} one-sample EEG messages, consumer work {work_us:g} us/message:")
    for name, r in (("ours (reliable+block)", ours), ("zenoh default", default)):
        print(f"  {name:22s} received {r['received']:6d}  missing {r['missing']:6d}  "
              f"p50 {r['latency_p50_ms']:.2f} ms  p99 {r['latency_p99_ms']:.2f} ms")
    assert ours["received"] == count and ours["missing"] == 0
    assert (ours["lost"], ours["reordered"], ours["duplicates"], ours["malformed"]) == (0, 0, 0, 0)


def test_unreachable_router_is_one_clear_error(procs):
    port = free_port()  # nothing listens there
    proc = procs(*probe("sub", "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}",
                        "--set", "zenoh.connect_timeout_ms=300"))
    code, report = proc.finish(timeout=30), proc.report()
    err = "".join(proc.stderr)
    assert code == 2 and report is None
    assert f"cannot open a Zenoh client session (connect to tcp/127.0.0.1:{port})" in err
    assert "Traceback" not in err


def test_bad_config_is_one_clear_error(procs, tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[zenoh]\nmode = 'server'\n")
    proc = procs(*probe("sub", "--config", str(path)))
    code = proc.finish(timeout=30)
    err = "".join(proc.stderr)
    assert code == 2 and "zenoh.mode must be one of router, peer, client, got 'server'" in err
    assert "Traceback" not in err


def test_ring_keeps_the_newest_and_counts_what_it_dropped():
    """A newest-only consumer (the controller's policy) behind a fast publisher, in this process."""
    from shared.service import QueuePolicy, Service, load_config

    port = free_port()
    config = load_config(overrides={"zenoh.listen": [f"tcp/127.0.0.1:{port}"], "site": "ringtest"}, environ={})
    seen: list[int] = []
    last = threading.Event()
    release = threading.Event()

    def slow_handler(msg: Any) -> None:
        release.wait(10)  # holds the worker, so the ring overflows behind it
        seen.append(msg.header.seq)
        if msg.header.seq == 199:
            last.set()

    with Service("ring-sub", config, handle_signals=False) as svc:
        sub = svc.subscribe(keys.robot_target("ringtest"), messages.RobotTarget, slow_handler,
                            policy=QueuePolicy.RING, capacity=1)
        svc.ready()
        session = peer_session(port)
        try:
            wait_for_service(session, "ringtest", "ring-sub", timeout=10)
            pub = Publisher(session, keys.robot_target("ringtest"), messages.RobotTarget)
            assert pub.wait_for_subscribers(10)
            for k in range(200):
                pub.put(messages.RobotTarget(x_m=k * 0.001))
            release.set()
            assert last.wait(20), f"newest target never arrived; saw {seen[-5:]}"
        finally:
            session.close()
        snap = sub.stats.snapshot()
    assert seen[-1] == 199 and seen == sorted(seen)
    assert snap.messages < 200  # the ring dropped some ...
    assert snap.messages + snap.superseded == 200 - seen[0]  # ... and every drop is a counted gap,
    assert snap.lost == 0  # superseded by a newer message by design, not lost
    assert snap.policy == "ring"


def _until(predicate, timeout: float) -> bool:
    """Poll ``predicate`` (updated by a Zenoh callback thread) until true, at most ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        threading.Event().wait(0.01)
    return True


def test_publisher_wanted_follows_subscribers_coming_and_going():
    port = free_port()
    a = open_session(ZenohSettings(mode="peer", listen=(f"tcp/127.0.0.1:{port}",)))
    b = peer_session(port)
    try:
        pub = Publisher(a, "neurogaze/lab1/robot/ee_state", messages.EndEffectorState)
        assert pub.wanted is False  # nobody subscribes yet: a message would be built for nobody
        sub = b.declare_subscriber("neurogaze/lab1/robot/**", lambda _sample: None)
        assert pub.wait_for_subscribers(10)  # Zenoh's own notification, awaited
        assert _until(lambda: pub.wanted, 5.0)
        sub.undeclare()
        assert _until(lambda: not pub.wanted, 10.0)
        pub.close()
        assert pub.wanted is False  # closed: no listener left, the last state stays
    finally:
        b.close()
        a.close()


def test_inline_handlers_keep_their_thread_state_between_messages():
    """Zenoh's threads enter Python once, not once per message (``bus._keep_thread_state``): a
    thread-local value set by one callback is still there in the next callback on that thread,
    which a thread state created and destroyed around each callback would have lost."""
    from shared.service import QueuePolicy, Subscription

    port = free_port()
    a = open_session(ZenohSettings(mode="peer", listen=(f"tcp/127.0.0.1:{port}",)))
    b = peer_session(port)
    local = threading.local()
    seen: list[tuple[int, int | None]] = []
    done = threading.Event()
    n = 60

    def handler(msg: Any) -> None:
        seen.append((threading.get_native_id(), getattr(local, "seq", None)))
        local.seq = msg.header.seq
        if msg.header.seq == n - 1:
            done.set()

    key = "neurogaze/lab1/robot/target"
    sub = Subscription(b, key, messages.RobotTarget, handler, policy=QueuePolicy.INLINE)
    try:
        pub = Publisher(a, key, messages.RobotTarget)
        assert pub.wait_for_subscribers(10)
        for k in range(n):
            pub.put(messages.RobotTarget(x_m=k * 0.001))
        assert done.wait(20), f"only {len(seen)} of {n} messages arrived"
    finally:
        sub.close()
        b.close()
        a.close()
    assert len(seen) == n
    assert threading.get_native_id() not in {tid for tid, _ in seen}  # Zenoh's threads, not this one
    first_on_thread = {}
    for i, (tid, _) in enumerate(seen):
        first_on_thread.setdefault(tid, i)
    later = [mark for i, (tid, mark) in enumerate(seen) if i != first_on_thread[tid]]
    assert later and all(mark is not None for mark in later), seen


def test_a_signal_that_lands_inside_stopping_wait_still_stops_the_service():
    """Python runs a signal handler in the main thread between two bytecodes, possibly while that
    thread holds the lock of the ``stopping`` event inside ``stopping.wait()``.  The handler must
    not wait for that lock (an ``Event.set()`` there never returned, seen in the fault lab).  Here
    a thread holds the event's lock the way ``wait()`` does and runs the handler meanwhile: the
    handler returns, and the service stops once the lock is released."""
    from shared.service import Service, load_config

    config = load_config(overrides={"zenoh.listen": [f"tcp/127.0.0.1:{free_port()}"], "site": "sigtest"}, environ={})
    svc = Service("sig-test", config, handle_signals=False)
    returned = threading.Event()

    def holder() -> None:
        with svc.stopping._cond:  # CPython's Event: Condition(Lock()), held during wait()'s bookkeeping
            svc._on_signal(signal.SIGTERM, None)
            returned.set()

    threading.Thread(target=holder, daemon=True).start()
    ok = returned.wait(10)
    if ok:  # (a handler stuck on the lock would make close(), which sets the event too, wait forever)
        svc.close()
    assert ok, "the signal handler waited for the lock its own thread holds"
    assert svc.stopping.wait(10), "the service did not stop after the signal"
