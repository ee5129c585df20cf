"""Helpers the integration and fault tests share (one copy of each)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

__all__ = ["ROOT", "LogProc", "Namespaces", "clean_env", "cli", "free_port", "ip"]


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (the kernel's pick)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """``ip ARGS`` (iproute2); a failure with ``check`` is a RuntimeError quoting its stderr."""
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if check and r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)} failed: {r.stderr.strip()}")
    return r


ROOT = Path(__file__).resolve().parents[1]


def clean_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """This process's environment without ``NEUROGAZE_*`` (a developer's own site, lake or config
    must not leak into a test), plus ``extra``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("NEUROGAZE_")}
    env.update(extra or {})
    return env


def cli(*args: str, timeout: float = 60.0, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """``python -m services.cli ARGS`` (the ``neurogaze`` command) run to its end, output captured."""
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=ROOT, env=env or clean_env(),
                          text=True, capture_output=True, timeout=timeout)


class LogProc:
    """A ``python ARGS`` subprocess (a service, the ``neurogaze`` command, a probe) whose JSON log
    lines on stderr are collected as they come, so a test awaits an event instead of sleeping.

    ``stdout`` and ``stderr`` keep every line; :meth:`wait_for` returns the first record with
    ``event == name`` (and the ``match`` fields) not returned before, failing with the log's tail
    when the process ends or ``timeout`` passes first.
    """

    def __init__(self, args: list[str], env: dict[str, str] | None = None) -> None:
        self.args = list(args)
        self.popen = subprocess.Popen([sys.executable, *self.args], cwd=ROOT, env=env or clean_env(), text=True,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        self._records: list[dict[str, Any]] = []
        self._taken = 0
        self._cond = threading.Condition()
        self._readers = [threading.Thread(target=self._read, args=(self.popen.stderr, self.stderr, True), daemon=True),
                         threading.Thread(target=self._read, args=(self.popen.stdout, self.stdout, False), daemon=True)]
        for reader in self._readers:
            reader.start()

    @classmethod
    def neurogaze(cls, *args: str, env: dict[str, str] | None = None) -> LogProc:
        """``python -m services.cli ARGS``."""
        return cls(["-m", "services.cli", *args], env)

    def _read(self, pipe: Any, sink: list[str], parse: bool) -> None:
        for line in pipe:
            record = None
            if parse:
                try:
                    record = json.loads(line)
                except json.JSONDecodeError:
                    pass
            with self._cond:
                sink.append(line)
                if isinstance(record, dict):
                    self._records.append(record)
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_for(self, event: str, timeout: float = 60.0, **match: Any) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for i in range(self._taken, len(self._records)):
                    r = self._records[i]
                    if r.get("event") == event and all(r.get(k) == v for k, v in match.items()):
                        self._taken = i + 1
                        return r
                left = deadline - time.monotonic()
                ended = self.popen.poll() is not None and not self._readers[0].is_alive()
                if left <= 0 or ended:
                    raise AssertionError(f"no {event!r} {match or ''} log line from {self.args}:\n"
                                         f"{''.join(self.stderr)[-4000:]}")
                self._cond.wait(min(left, 0.5))

    def finish(self, timeout: float = 60.0) -> int:
        """Wait for the process to end by itself; its exit code (both pipes read to the end)."""
        self.popen.wait(timeout=timeout)
        for reader in self._readers:
            reader.join(10)
        return self.popen.returncode

    def report(self) -> dict[str, Any] | None:
        """The JSON object on the last line of stdout (after :meth:`finish`), if any."""
        out = "".join(self.stdout).strip()
        return json.loads(out.splitlines()[-1]) if out else None

    def stop(self, timeout: float = 20.0) -> int:
        """SIGTERM (if still running), then wait; killed after ``timeout``.  The exit code."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            return self.popen.wait(10)

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.wait(10)


class Namespaces:
    """Hosts as network namespaces on one bridge (in the ``hub`` host's namespace), each with its
    address on a /24: one veth pair per other host, one end inside it, the other on the bridge
    (:attr:`ports`: the hub-side end per host, which a fault test takes down to cut that host off).

    :meth:`create` raises PermissionError where the kernel refuses namespaces or bridges (a test
    then skips locally and fails in CI, :func:`tests.setting.unavailable`); :meth:`remove` deletes
    every namespace created (and so their interfaces) and returns those it could not.
    """

    def __init__(self, addresses: dict[str, str], prefix: str, *, hub: str = "compute") -> None:
        self.tag = f"{os.getpid() % 100000}"
        self.addresses = dict(addresses)
        self.hub = hub
        self.ns = {host: f"{prefix}-{host[:3]}-{self.tag}" for host in addresses}
        self._inside = {host: f"{prefix}{host[0]}{self.tag}" for host in addresses if host != hub}
        self.ports = {host: f"{name}b" for host, name in self._inside.items()}
        self.created: list[str] = []

    def create(self) -> None:
        for name in self.ns.values():
            r = ip("netns", "add", name, check=False)
            if r.returncode != 0:
                raise PermissionError(r.stderr.strip() or f"ip netns add exited {r.returncode}")
            self.created.append(name)
        hub = self.ns[self.hub]
        r = ip("-n", hub, "link", "add", "br0", "type", "bridge", check=False)
        if r.returncode != 0:
            raise PermissionError(f"no bridge device inside a namespace: {r.stderr.strip()}")
        for host, ns in self.ns.items():
            ip("-n", ns, "link", "set", "lo", "up")
            if host == self.hub:
                continue  # the hub's own address is on the bridge
            inside, outside = self._inside[host], self.ports[host]
            ip("link", "add", inside, "type", "veth", "peer", "name", outside)
            ip("link", "set", inside, "netns", ns)
            ip("link", "set", outside, "netns", hub)
            ip("-n", hub, "link", "set", outside, "master", "br0")
            ip("-n", hub, "link", "set", outside, "up")
            ip("-n", ns, "addr", "add", f"{self.addresses[host]}/24", "dev", inside)
            ip("-n", ns, "link", "set", inside, "up")
        ip("-n", hub, "addr", "add", f"{self.addresses[self.hub]}/24", "dev", "br0")
        ip("-n", hub, "link", "set", "br0", "up")

    def remove(self) -> list[str]:
        left = []
        for name in self.created:
            r = ip("netns", "del", name, check=False)
            if r.returncode != 0:
                left.append(f"{name}: {r.stderr.strip()}")
        self.created.clear()
        return left
