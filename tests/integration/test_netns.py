"""The three-host layout of deploy/README.md, with a network namespace per host.

The test builds three namespaces, "amplifier" (10.200.0.1), "compute" (10.200.0.2) and "robot"
(10.200.0.3), joined by veth pairs on a bridge inside "compute" (a switch: any host reaches any
other), and runs in each exactly what ``deploy/`` prescribes for that role, with the role's files
unchanged: its router (``deploy/roles/<role>.toml`` + ``deploy/zenoh/<role>-router.json5``) and its
services (``--config deploy/roles/<role>.toml``); then ``neurogaze session`` on the compute host.

It asserts that the session completes with Table I's metrics in range, that nothing was lost on the
lossless streams (each receiver's sequence gaps, from the services' health), and that the hosts were
joined only through the documented endpoints: every TCP connection that leaves a namespace's loopback
belongs to that host's router and uses a router port.  The namespaces are removed however the test
ends.  Skipped, with the kernel's answer, only where the kernel refuses to create the namespaces.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.setting import unavailable
from tests.helpers import Namespaces

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
ADDRESSES = {"amplifier": "10.200.0.1", "compute": "10.200.0.2", "robot": "10.200.0.3"}
SERVICES = {"amplifier": ("acquisition",), "compute": ("preprocessing", "decoder"), "robot": ("controller", "simulator")}
ROUTER_PORT = 7447  # the routers' port in deploy/roles/*.toml

# Asks the compute host's router, from inside the compute namespace, for every service's health.
_HEALTH = """
import json, sys
from shared.service import Service, load_config, query_health
names = sys.argv[1].split(",")
with Service("netns-check", load_config(sys.argv[2])) as svc:
    out = {}
    for name in names:
        h = query_health(svc.session, svc.site, name, timeout=10.0)
        out[name] = {"host": h.host, "pid": h.pid, "streams": {
            s.key: {"direction": int(s.direction), "messages": s.messages, "lost": s.lost,
                    "malformed": s.malformed} for s in h.streams}}
print(json.dumps(out))
"""


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("NEUROGAZE_")}
    env["MUJOCO_GL"] = env.get("MUJOCO_GL", "egl")
    # A service that aborts (SIGABRT) or segfaults leaves the Python stacks of every thread in its log.
    env["PYTHONFAULTHANDLER"] = "1"
    env["RUST_BACKTRACE"] = "1"
    return env


def _connections(ns: str) -> list[tuple[str, str, list[int]]]:
    """Established TCP connections in ``ns``: (local address:port, peer address:port, pids)."""
    r = subprocess.run(["ip", "netns", "exec", ns, "ss", "-tnpH", "state", "established"],
                       capture_output=True, text=True, timeout=20, check=True)
    rows = []
    for line in r.stdout.splitlines():
        parts = line.split()
        # Recv-Q Send-Q Local Peer [users:(("python",pid=N,fd=M),...)]
        pids = [int(chunk.split(",")[0]) for chunk in line.split("pid=")[1:]]
        rows.append((parts[2], parts[3], pids))
    return rows


@pytest.fixture
def hosts():
    if shutil.which("ip") is None:
        unavailable("the ip command (iproute2) is not installed")
    h = Namespaces(ADDRESSES, "ng")
    try:
        h.create()
    except PermissionError as exc:
        h.remove()
        unavailable(f"the kernel refused to create network namespaces: {exc}")
    try:
        yield h
    finally:
        left = h.remove()
        assert not left, f"namespaces left behind: {left}"


def test_three_hosts_in_namespaces_run_a_session_through_the_documented_endpoints(hosts, tmp_path):
    env = _env()
    procs: dict[str, subprocess.Popen] = {}
    logs = []

    def start(label: str, role: str, args: list[str]) -> subprocess.Popen:
        log = open(tmp_path / f"{label}.log", "w")
        logs.append(log)
        cmd = ["ip", "netns", "exec", hosts.ns[role], sys.executable, *args]
        procs[label] = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        return procs[label]

    def tail(label: str) -> str:
        return (tmp_path / f"{label}.log").read_text()[-2500:]

    try:
        for role in ADDRESSES:
            config = str(DEPLOY / "roles" / f"{role}.toml")
            start(f"router-{role}", role, ["-m", "services.cli", "router", "--name", f"router-{role}", "--config", config,
                                           "--zenoh-config", str(DEPLOY / "zenoh" / f"{role}-router.json5")])
            for name in SERVICES[role]:
                start(name, role, ["-m", f"services.{name}", "--config", config])
        compute_cfg = str(DEPLOY / "roles" / "compute.toml")
        session = subprocess.run(
            ["ip", "netns", "exec", hosts.ns["compute"], sys.executable, "-m", "services.cli", "session",
             "--config", compute_cfg, "--subject", "B", "--experiment", "I",
             "--calibration-seconds", "20", "--test-seconds", "10", "--json", "--timeout", "40",
             "--force"],  # a 20 s calibration may fail fit's acceptance rule; this test is about the layout
            cwd=ROOT, env=env, capture_output=True, text=True, timeout=150,
        )
        crashed = {n: p.returncode for n, p in procs.items() if p.poll() is not None}
        assert not crashed, f"services exited during the session: {crashed}\n" + "\n".join(tail(n) for n in crashed)
        assert session.returncode == 0, session.stderr[-3000:]
        report = json.loads(session.stdout.strip().splitlines()[-1])

        test = report["test"]
        assert all(t["missing"] == 0 for t in report["calibration"]["trials"]), report["calibration"]
        assert test["samples"] == 10 * 500 and test["missing"] == 0, test
        # Table I's metrics for the trial. How well a 20 s calibration decodes depends on which stretch
        # of the reach cycle it caught (one axis has come out near chance on the same host): here the
        # decoder must track the movement on most axes with errors of centimetres, not be perfect.
        # (y, the synthetic subject's weakest axis, came out at 20.2 cm once, with CC -0.31.)
        cc = [test["cc"][ax] for ax in "xyz"]
        assert all(-1.0 <= c < 0.999 for c in cc) and sorted(cc)[1] > 0.3, test
        assert all(0.1 < test["rmse_cm"][ax] < 25.0 for ax in "xyz"), test

        names = [n for role in SERVICES for n in SERVICES[role]]
        check = subprocess.run(
            ["ip", "netns", "exec", hosts.ns["compute"], sys.executable, "-c", _HEALTH, ",".join(names), compute_cfg],
            cwd=ROOT, env=env, capture_output=True, text=True, timeout=60,
        )
        assert check.returncode == 0, check.stderr[-3000:]
        health = json.loads(check.stdout.strip().splitlines()[-1])
        # Each service answered from its own host: the pids are those started in its namespace.
        for role, role_services in SERVICES.items():
            for name in role_services:
                assert health[name]["pid"] == procs[name].pid, (name, health[name]["pid"], procs[name].pid)

        def stream(service: str, suffix: str, direction: int) -> dict:
            found = [s for k, s in health[service]["streams"].items() if k.endswith(suffix) and s["direction"] == direction]
            assert len(found) == 1, (service, suffix, health[service]["streams"].keys())
            return found[0]

        published, subscribed = 1, 2
        lossless = [("eeg/raw", "acquisition", "preprocessing"), ("tracker/raw", "acquisition", "preprocessing"),
                    ("features", "preprocessing", "decoder"), ("decoder/position", "decoder", "controller")]
        for key, sender, receiver in lossless:
            sent, got = stream(sender, key, published), stream(receiver, key, subscribed)
            # No sequence gap at the receiver, on the far side of one or two routers.
            assert got["lost"] == 0 and got["malformed"] == 0, (key, got)
            # The streams still flow while health is asked, one service after the other: counts only
            # roughly agree (the receiver also misses what was sent before it subscribed).
            assert got["messages"] > 0 and abs(sent["messages"] - got["messages"]) < sent["messages"], (key, sent, got)
        assert stream("preprocessing", "eeg/raw", subscribed)["messages"] >= (20 + 10) * 500  # calibration + test
        assert stream("decoder", "features", subscribed)["messages"] >= 10 * 500  # made once the model is in use
        assert stream("simulator", "robot/command", subscribed)["messages"] > 10 * 500

        # Only the documented endpoints: whatever leaves a host's loopback is its router's, on a router port.
        for role, ns in hosts.ns.items():
            outside = [c for c in _connections(ns) if not c[0].startswith("127.")]
            assert outside, f"{role}: no connection to another host"
            for local, peer, pids in outside:
                assert pids == [procs[f"router-{role}"].pid], (role, local, peer, pids)
                ports = {int(local.rsplit(":", 1)[1]), int(peer.rsplit(":", 1)[1])}
                assert ROUTER_PORT in ports, (role, local, peer)
                assert peer.rsplit(":", 1)[0] in ADDRESSES.values(), (role, peer)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 20
        for p in procs.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for log in logs:
            log.close()
    codes = {n: p.returncode for n, p in procs.items()}
    failed = [n for n, c in codes.items() if c != 0]
    assert not failed, f"{codes}\n" + "\n".join(f"--- {n}:\n{tail(n)}" for n in failed)
