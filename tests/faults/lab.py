"""A lab of our own: the three hosts of deploy/README.md in network namespaces, locked down as
deploy/SECURITY.md prescribes, with the means to break it.

:class:`Lab` builds the namespaces "amplifier" (10.200.0.1), "compute" (10.200.0.2) and "robot"
(10.200.0.3) on a bridge inside "compute" (the lab's switch), issues the lab's certificates and
renders each host's TLS + access-control files with ``neurogaze deploy certs|acl`` (the same code
that wrote deploy/security, only with the certificates in a temporary folder), and starts routers and
services exactly as the hosts would: ``deploy/roles/<host>.toml`` unchanged, the host's
``neurogaze.env`` in the environment, the role's JSON5 as ``--zenoh-config``.

Faults: :meth:`Lab.cut` takes a host's cable out of the switch (its bridge port down: the kernel
keeps the TCP connections, packets go nowhere) and :meth:`Lab.restore` puts it back; :meth:`Lab.kill`
and :meth:`Lab.start` kill and restart a service.  Every namespace, mount and process is removed
however the test ends.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tests.helpers import Namespaces
from tests.helpers import ip as _ip

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
ADDRESSES = {"amplifier": "10.200.0.1", "compute": "10.200.0.2", "robot": "10.200.0.3"}
HOSTS_ARG = ",".join(f"{h}={a}" for h, a in ADDRESSES.items())
#: The host of each service (deploy/README.md) and the module that runs it.
SERVICE_HOST = {"acquisition": "amplifier", "preprocessing": "compute", "decoder": "compute",
                "recorder": "compute", "controller": "robot", "simulator": "robot"}
#: An observer on the robot host, for the tests only: it reads the arm's commands and state there.
WITNESS_ROLE = "witness"


def _neurogaze(*args: str) -> None:
    r = subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        raise RuntimeError(f"neurogaze {' '.join(args)} failed: {r.stderr.strip()}")


class Proc:
    """One process in a host: its stderr JSON log lines kept, events awaited on a condition."""

    def __init__(self, label: str, cmd: list[str], env: dict[str, str], log: Path) -> None:
        self.label = label
        self.log_path = log
        self._log = open(log, "w")
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self.popen = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                      text=True, bufsize=1)
        self._reader = threading.Thread(target=self._read, name=f"read {label}", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            self._log.write(line)
            self._log.flush()
            with self._cond:
                self.lines.append(line)
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_for_line(self, predicate: Callable[[str], bool], timeout: float) -> str | None:
        """The first line (old or new) for which ``predicate`` holds, or None after ``timeout``."""
        deadline = time.monotonic() + timeout
        seen = 0
        with self._cond:
            while True:
                for line in self.lines[seen:]:
                    if predicate(line):
                        return line
                seen = len(self.lines)
                left = deadline - time.monotonic()
                if left <= 0 or (self.popen.poll() is not None and not self._reader.is_alive()):
                    return None
                self._cond.wait(min(left, 0.5))

    def events(self, name: str) -> list[dict[str, Any]]:
        """The JSON log records with ``event == name``."""
        out = []
        with self._cond:
            lines = list(self.lines)
        for line in lines:
            if line.startswith("{"):
                try:
                    rec = json.loads(line)
                except ValueError:
                    continue
                if rec.get("event") == name:
                    out.append(rec)
        return out

    def tail(self, n: int = 2500) -> str:
        with self._cond:
            return "".join(self.lines)[-n:]

    def stop(self, sig: int | None = signal.SIGTERM, timeout: float = 20.0) -> int:
        """Send ``sig`` (None: it was sent already; a second SIGTERM would hit the default handler
        the service restores while closing) and reap the process; its exit code."""
        if sig is not None and self.popen.poll() is None:
            self.popen.send_signal(sig)
        try:
            code = self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            code = self.popen.wait()
        self._reader.join(5)
        self._log.close()
        return code


class Lab:
    """Three hosts in namespaces, secured; see the module docstring."""

    def __init__(self, tmp: Path, *, extra_roles: dict[str, str] | None = None,
                 grants: list[str] | None = None, speed: float = 1.0) -> None:
        self.tmp = tmp
        self.speed = speed  # the acquisition's [acquisition] speed (1.0: real time); see LAB_SPEED
        self.net = Namespaces(ADDRESSES, "ng8")
        self.ns, self.ports = self.net.ns, self.net.ports
        self.mounts: list[Path] = []
        self.procs: dict[str, Proc] = {}
        self.starts: dict[str, int] = {}  # processes started per label: numbers their logs
        self.extra_roles = extra_roles or {}
        self.grants = grants or []
        self.certs = tmp / "certs"
        self.model: Path | None = None  # a model file for sessions that skip calibration
        self.security = tmp / "security"

    # --- building ----------------------------------------------------------------------------------

    def create(self) -> None:
        """Namespaces and the switch (:class:`tests.helpers.Namespaces`); PermissionError where the kernel refuses."""
        self.net.create()

    def secure(self) -> None:
        """The lab CA, every host's certificates and its TLS + access-control files."""
        roles = [f"{h}={'+'.join(self.default_roles(h) + ([r] if r else []))}" for h, r in
                 ((h, self.extra_roles.get(h, "")) for h in ADDRESSES)]
        role_args = [a for r in roles for a in ("--role", r)]
        _neurogaze("deploy", "certs", "--out", str(self.certs), "--hosts", HOSTS_ARG, *role_args)
        grant_args = [a for g in self.grants for a in ("--grant", g)]
        _neurogaze("deploy", "acl", "--out", str(self.security), "--hosts", HOSTS_ARG, *role_args,
                   "--cert-dir", str(self.certs / "{host}"), *grant_args)

    @staticmethod
    def default_roles(host: str) -> list[str]:
        from shared.security.layout import DEFAULT_HOST_ROLES

        return list(DEFAULT_HOST_ROLES[host])

    def env(self, host: str, **extra: str) -> dict[str, str]:
        """The environment of a process on ``host``: the host's neurogaze.env over a clean one."""
        env = {k: v for k, v in os.environ.items() if not k.startswith("NEUROGAZE_")}
        env["MUJOCO_GL"] = env.get("MUJOCO_GL", "egl")
        for line in (self.security / host / "neurogaze.env").read_text().splitlines():
            if line and not line.startswith("#"):
                k, _, v = line.partition("=")
                env[k] = v
        env.update(extra)
        return env

    def zenoh_config(self, host: str, role: str) -> str:
        return str(self.security / host / f"{role}.json5")

    def role_config(self, host: str) -> str:
        return str(DEPLOY / "roles" / f"{host}.toml")

    # --- processes ---------------------------------------------------------------------------------

    def run_in(self, host: str, label: str, args: list[str], *, env: dict[str, str] | None = None) -> Proc:
        """Start ``python ARGS`` in ``host``'s namespace as ``label``."""
        cmd = ["ip", "netns", "exec", self.ns[host], sys.executable, *args]
        old = self.procs.get(label)
        if old is not None and old.popen.poll() is None:
            # Still running (a test failed before stopping it): replaced in ``procs`` it would
            # outlive the lab and its namespaces, so it is stopped first.
            old.stop(signal.SIGKILL, timeout=10)
        n = self.starts.get(label, 0)
        self.starts[label] = n + 1
        proc = Proc(label, cmd, env or self.env(host), self.tmp / f"{label}.{n}.log")
        self.procs[label] = proc
        return proc

    def start_router(self, host: str) -> Proc:
        return self.run_in(host, f"router-{host}", [
            "-m", "services.cli", "router", "--name", f"router-{host}", "--config", self.role_config(host),
            "--zenoh-config", self.zenoh_config(host, "router")])

    def start(self, service: str, *extra: str, env: dict[str, str] | None = None) -> Proc:
        """Start (or restart) ``service`` on its host with its role's certificate."""
        host = SERVICE_HOST[service]
        if service == "acquisition" and self.speed != 1.0:
            extra = ("--set", f"acquisition.speed={self.speed:g}", *extra)
        return self.run_in(host, service, ["-m", f"services.{service}", "--config", self.role_config(host),
                                           "--zenoh-config", self.zenoh_config(host, service), *extra], env=env)

    def start_witness(self, host: str, role: str, streams: list[str], window_ms: float = 50.0,
                      slow_us: float = 0.0) -> Proc:
        """Start a :mod:`tests.faults.witness` of ``streams`` on ``host`` with ``role``'s certificate."""
        return self.run_in(host, role, ["-m", "tests.faults.witness", "--name", role, "--keys", ",".join(streams),
                                        "--window-ms", str(window_ms), "--slow-us", str(slow_us),
                                        "--config", self.role_config(host),
                                        "--zenoh-config", self.zenoh_config(host, role)])

    def kill(self, label: str) -> int:
        """SIGKILL ``label`` and reap it; returns its exit code."""
        return self.procs[label].stop(signal.SIGKILL)

    # --- faults ------------------------------------------------------------------------------------

    def cut(self, host: str) -> None:
        """Pull ``host``'s cable out of the switch: its bridge port goes down."""
        _ip("-n", self.ns["compute"], "link", "set", self.ports[host], "down")

    def restore(self, host: str) -> None:
        """Plug it back in."""
        _ip("-n", self.ns["compute"], "link", "set", self.ports[host], "up")

    def small_disk(self, name: str, size_mb: int) -> Path:
        """A tmpfs of ``size_mb`` MB mounted at ``tmp/name`` (unmounted by :meth:`remove`)."""
        path = self.tmp / name
        path.mkdir()
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(path)],
                           capture_output=True, text=True, timeout=20)
        if r.returncode != 0:
            raise PermissionError(f"cannot mount a tmpfs: {r.stderr.strip()}")
        self.mounts.append(path)
        return path

    # --- tearing down ------------------------------------------------------------------------------

    def stop_all(self) -> dict[str, int]:
        """SIGTERM every process still running (services first, routers last); their exit codes."""
        codes = {}
        running = [n for n in sorted(self.procs, key=lambda n: n.startswith("router-"))
                   if self.procs[n].popen.poll() is None]
        for label in running:
            if not label.startswith("router-"):
                self.procs[label].popen.send_signal(signal.SIGTERM)
        for label in running:
            proc = self.procs[label]
            if label.startswith("router-"):  # routers last: SIGTERM once their clients are gone
                codes[label] = proc.stop()
            else:
                codes[label] = proc.stop(None)
        return codes

    def remove(self) -> list[str]:
        """Kill what is left, unmount, delete the namespaces; returns what could not be removed."""
        for proc in self.procs.values():
            if proc.popen.poll() is None:
                proc.stop(signal.SIGKILL, timeout=10)
        left = []
        for path in self.mounts:
            r = subprocess.run(["umount", str(path)], capture_output=True, text=True, timeout=20)
            if r.returncode != 0:
                left.append(f"mount {path}: {r.stderr.strip()}")
        self.mounts.clear()
        return left + self.net.remove()


def lab_or_skip(tmp: Path, **kwargs: Any) -> Lab:
    """A created and secured :class:`Lab`, or a skip (a failure in CI) with the kernel's answer."""
    from tests.setting import unavailable

    if shutil.which("ip") is None:
        unavailable("the ip command (iproute2) is not installed")
    lab = Lab(tmp, **kwargs)
    try:
        lab.create()
    except PermissionError as exc:
        lab.remove()
        unavailable(f"the kernel refused to create network namespaces: {exc}")
    try:
        lab.secure()
    except BaseException:
        lab.remove()
        raise
    return lab
