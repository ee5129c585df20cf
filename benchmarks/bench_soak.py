"""Soak: the whole live chain at real time for an hour, memory and latency flat (issue 8).

Starts a router, the five services and the recorder on this machine, announces a model fitted
offline (so the decoder decodes and the arm tracks from the first second), opens a session the
recorder writes, and every ``--interval`` seconds samples, per process, its resident memory
(``/proc/<pid>/status`` VmRSS) and CPU time, and from the services' health the latency from an EEG
sample leaving acquisition to its joint command reaching the simulator (p50/p99 of the last ~8 s) and
every receiver's lost count.  At the end it fits a line through each series and prints, per process,
memory at the start and the end and its growth per hour, latency at the start and the end, total
samples lost, and a verdict: flat when memory grew less than 5 % (or 5 MB) and p50 latency less
than 25 % over the run, judged against the run's own first minutes (the baseline: figures are ratios
to the same command's start, the machines being noisy).

``--secure`` runs the same chain locked down as deploy/SECURITY.md prescribes: a lab CA and role
certificates from ``neurogaze deploy certs``, the router with TLS (mutual authentication) and the
access control of ``neurogaze deploy acl``, every service a TLS client with its own certificate.

Usage (one hour by default; not run in CI)::

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_soak.py [--minutes 60] [--interval 60] [--secure] [--no-record]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SERVICES = ("acquisition", "preprocessing", "decoder", "controller", "simulator")
_TICK = os.sysconf("SC_CLK_TCK")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rss_mb(pid: int) -> float | None:
    """Resident memory of ``pid`` in MB, None once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / _TICK


def offline_model(tmp: Path) -> Path:
    """A model fitted on two synthetic recordings of subject B (a few seconds)."""
    trains = []
    for seed in (21, 22):
        folder = tmp / f"train{seed}"
        subprocess.run([sys.executable, "-m", "services.cli", "simulate-subject", "--subject", "B", "--experiment", "I",
                        "--seconds", "20", "--seed", str(seed), "--out", str(folder)],
                       cwd=ROOT, check=True, capture_output=True)
        trains += ["--train", str(folder / "eeg.bdf"), str(folder / "positions.csv")]
    out = tmp / "model.json"
    subprocess.run([sys.executable, "-m", "services.cli", "fit", *trains, "--out", str(out)], cwd=ROOT, check=True,
                   capture_output=True)
    return out


class Stack:
    """Router, services and recorder on localhost; with ``secure``, TLS + access control on loopback."""

    def __init__(self, tmp: Path, *, secure: bool, record: bool) -> None:
        self.tmp = tmp
        self.secure = secure
        port = free_port()
        self.endpoint = f"{'tls' if secure else 'tcp'}/127.0.0.1:{port}"
        self.names = ["router", *SERVICES] + (["recorder"] if record else [])
        self.zenoh_files: dict[str, str] = {}
        if secure:
            self._secure(port)
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: list[Any] = []

    def _secure(self, port: int) -> None:
        from shared.security.layout import DEFAULT_HOST_ROLES, HostSpec, Layout
        from shared.security.pki import issue_certificates
        from shared.security.policy import render_router_config, render_service_config, to_json5

        roles = tuple(dict.fromkeys(r for rs in DEFAULT_HOST_ROLES.values() for r in rs))
        hosts = (HostSpec("soak", ("127.0.0.1",), roles),)
        issue_certificates(self.tmp / "certs", hosts, days=2)
        layout = Layout(hosts, port=port, cert_dir=str(self.tmp / "certs" / "{host}"))
        path = self.tmp / "router.json5"
        path.write_text(to_json5(render_router_config(layout, "soak")))
        self.zenoh_files["router"] = str(path)
        for role in roles:
            path = self.tmp / f"{role}.json5"
            path.write_text(to_json5(render_service_config(layout, role)))
            self.zenoh_files[role] = str(path)

    def client_args(self, role: str) -> list[str]:
        if not self.secure:
            return ["--mode", "peer", "--connect", self.endpoint]
        return ["--mode", "client", "--connect", self.endpoint, "--set", "zenoh.listen=",
                "--zenoh-config", self.zenoh_files[role]]

    def start(self, lake: Path) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("NEUROGAZE_")}
        env.setdefault("MUJOCO_GL", "egl")
        py = sys.executable
        for name in self.names:
            if name == "router":
                cmd = [py, "-m", "services.cli", "router", "--listen", self.endpoint]
                if self.secure:
                    cmd += ["--zenoh-config", self.zenoh_files["router"]]
            else:
                cmd = [py, "-m", f"services.{name}", *self.client_args(name)]
                if name == "recorder":
                    cmd += ["--lake", str(lake), "--set", "recorder.index=false"]
            log = open(self.tmp / f"{name}.log", "w")
            self._logs.append(log)
            self.procs[name] = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=log)
            if name == "router":
                time.sleep(1.0)  # the services' connect timeout is 10 s; a head start keeps the log clean

    def stop(self) -> dict[str, int]:
        """SIGTERM the services, then the router once they are gone; their exit codes."""
        codes = {}
        order = [n for n in self.procs if n != "router"]
        for group in (order, ["router"] if "router" in self.procs else []):
            for name in group:
                if self.procs[name].poll() is None:
                    self.procs[name].send_signal(signal.SIGTERM)
            for name in group:
                try:
                    codes[name] = self.procs[name].wait(timeout=30)
                except subprocess.TimeoutExpired:
                    self.procs[name].kill()
                    codes[name] = self.procs[name].wait()
        for f in self._logs:
            f.close()
        return codes


def slope_per_hour(t: list[float], y: list[float]) -> float:
    """Least-squares slope of ``y`` over ``t`` (seconds), per hour; NaN with fewer than 3 points."""
    t_a, y_a = np.asarray(t, float), np.asarray(y, float)
    ok = np.isfinite(y_a)
    if ok.sum() < 3:
        return float("nan")
    return float(np.polyfit(t_a[ok], y_a[ok], 1)[0] * 3600.0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=60.0, help="length of the soak (default 60)")
    parser.add_argument("--interval", type=float, default=60.0, help="seconds between samples (default 60)")
    parser.add_argument("--secure", action="store_true", help="TLS + access control, as deploy/SECURITY.md")
    parser.add_argument("--no-record", action="store_true", help="without the recorder")
    parser.add_argument("--json", action="store_true", help="end with one JSON object")
    args = parser.parse_args(argv)

    from shared import keys, messages
    from shared.live.models import announcement
    from shared.model_file import load_model
    from shared.service import Service, load_config, message_encoding, query_health, wait_for_services

    tmp = Path(tempfile.mkdtemp(prefix="neurogaze-soak-"))
    lake = tmp / "lake"
    stack = Stack(tmp, secure=args.secure, record=not args.no_record)
    print(f"[soak] fitting a model offline; {'secure (TLS + access control)' if args.secure else 'plain'} "
          f"stack on {stack.endpoint}; {args.minutes:g} min, a sample every {args.interval:g} s", flush=True)
    model = load_model(offline_model(tmp))
    stack.start(lake)
    codes: dict[str, int] = {}
    samples: list[dict[str, Any]] = []
    try:
        overrides = {}
        if args.secure:
            overrides = {"zenoh.mode": "client", "zenoh.connect": [stack.endpoint], "zenoh.listen": [],
                         "zenoh.config_file": stack.zenoh_files["session"]}
        else:
            overrides = {"zenoh.mode": "peer", "zenoh.connect": [stack.endpoint]}
        with Service("session", load_config(overrides=overrides)) as svc:
            site = svc.site
            msg, version = announcement(model, subject="B")
            current = {"msg": msg}
            svc.session.declare_queryable(keys.model_current(site), lambda q: q.reply(
                keys.model_current(site), messages.encode(current["msg"]),
                encoding=message_encoding(messages.ModelAnnouncement)))
            events = svc.publisher(keys.session_events(site), messages.SessionEvent)
            announce = svc.publisher(keys.model_announce(site), messages.ModelAnnouncement)
            svc.ready()
            wait_for_services(svc.session, site, [n for n in stack.names if n != "router"], 120)
            session_id = uuid.uuid4().hex[:12]
            start = messages.SessionEvent(kind=messages.EventKind.SESSION_START, subject="B", experiment="I")
            start.header.session_id = session_id
            events.put(start)
            announce.put(msg)
            t0 = time.monotonic()
            cpu0 = {n: cpu_s(p.pid) for n, p in stack.procs.items()}
            deadline = t0 + args.minutes * 60.0
            nxt = t0 + min(args.interval, 10.0)  # a first sample early: the baseline
            while True:
                if svc.stopping.wait(max(0.0, nxt - time.monotonic())):
                    break
                now = time.monotonic()
                sample: dict[str, Any] = {"t": now - t0, "rss_mb": {}, "lost": 0, "ring_dropped": 0, "alive": {}}
                for name, p in stack.procs.items():
                    sample["rss_mb"][name] = rss_mb(p.pid)
                    sample["alive"][name] = p.poll() is None
                try:
                    sim = query_health(svc.session, site, "simulator", timeout=5.0)
                    cmd = next(s for s in sim.streams if s.key.endswith("robot/command"))
                    sample["p50_ms"], sample["p99_ms"] = cmd.acq_latency_p50_ms, cmd.acq_latency_p99_ms
                    sample["commands"] = cmd.messages
                    lost = ring = 0
                    for name in SERVICES:
                        h = query_health(svc.session, site, name, timeout=5.0)
                        for s in h.streams:
                            if s.direction != messages.Direction.SUBSCRIBED:
                                continue
                            # A ring (newest-only) subscription drops the older by design: counted apart.
                            if s.policy == "ring":
                                ring += s.lost
                            else:
                                lost += s.lost
                    sample["lost"], sample["ring_dropped"] = lost, ring
                except Exception as exc:  # a service gone: the sample says so, the soak goes on
                    sample["error"] = str(exc)
                samples.append(sample)
                rss = ", ".join(f"{n} {v:.0f}" for n, v in sample["rss_mb"].items() if v is not None)
                print(f"[soak] {sample['t'] / 60:6.1f} min  p50 {sample.get('p50_ms', float('nan')):.2f} ms  "
                      f"p99 {sample.get('p99_ms', float('nan')):.1f} ms  lost {sample['lost']} (ring {sample['ring_dropped']})  "
                      f"RSS MB: {rss}"
                      + (f"  ({sample['error']})" if "error" in sample else ""), flush=True)
                if now >= deadline:
                    break
                nxt = min(nxt + args.interval, deadline)
            elapsed = time.monotonic() - t0
            cpu = {n: (cpu_s(p.pid) or 0.0) - (cpu0[n] or 0.0) for n, p in stack.procs.items()}
            end = messages.SessionEvent(kind=messages.EventKind.SESSION_END, subject="B", experiment="I")
            end.header.session_id = session_id
            events.put(end)
    finally:
        codes = stack.stop()
    files = sorted(lake.rglob("*.mcap")) if lake.exists() else []
    size = sum(f.stat().st_size for f in files)
    report = _report(samples, elapsed, cpu, codes, size, args)
    if args.json:
        print(json.dumps(report))
    shutil.rmtree(tmp, ignore_errors=True)
    return 0 if report["flat"] and all(c == 0 for c in codes.values()) else 1


def _report(samples: list[dict[str, Any]], elapsed: float, cpu: dict[str, float], codes: dict[str, int],
            recorded_bytes: int, args: argparse.Namespace) -> dict[str, Any]:
    t = [s["t"] for s in samples]
    base = samples[: max(1, min(3, len(samples) // 3))]  # the first samples: the run's own baseline
    last = samples[-max(1, min(3, len(samples) // 3)):]
    out: dict[str, Any] = {"minutes": round(elapsed / 60, 2), "secure": args.secure, "processes": {}}
    flat = True
    print(f"\nsoak of {elapsed / 60:.1f} min ({'secure' if args.secure else 'plain'}), {len(samples)} samples")
    print(f"{'process':<14}{'RSS start':>11}{'RSS end':>10}{'MB/hour':>9}{'CPU cores':>11}  exit")
    for name in codes:
        series = [s["rss_mb"].get(name) for s in samples]
        vals = [v for v in series if v is not None]
        if not vals:
            continue
        b = float(np.median([s["rss_mb"][name] for s in base if s["rss_mb"].get(name) is not None]))
        e = float(np.median([s["rss_mb"][name] for s in last if s["rss_mb"].get(name) is not None]))
        rate = slope_per_hour(t, [float("nan") if v is None else v for v in series])
        growth = e - b
        ok = growth < max(0.05 * b, 5.0)
        flat &= ok
        cores = cpu.get(name, 0.0) / elapsed if elapsed else float("nan")
        print(f"{name:<14}{b:>10.1f} {e:>9.1f} {rate:>8.1f} {cores:>10.2f}  {codes[name]}{'' if ok else '  GREW'}")
        out["processes"][name] = {"rss_start_mb": round(b, 1), "rss_end_mb": round(e, 1), "mb_per_hour": round(rate, 2),
                                  "cpu_cores": round(cores, 3), "exit": codes[name]}
    p50 = [s.get("p50_ms", float("nan")) for s in samples]
    p99 = [s.get("p99_ms", float("nan")) for s in samples]
    b50 = float(np.nanmedian([s.get("p50_ms", np.nan) for s in base]))
    e50 = float(np.nanmedian([s.get("p50_ms", np.nan) for s in last]))
    b99 = float(np.nanmedian([s.get("p99_ms", np.nan) for s in base]))
    e99 = float(np.nanmedian([s.get("p99_ms", np.nan) for s in last]))
    lat_ok = bool(np.isfinite(e50) and e50 < 1.25 * b50 + 0.05)
    flat &= lat_ok
    lost = samples[-1]["lost"] if samples else 0
    ring = samples[-1]["ring_dropped"] if samples else 0
    total_cores = sum(cpu.values()) / elapsed if elapsed else float("nan")
    print(f"latency acquisition -> simulator: p50 {b50:.2f} -> {e50:.2f} ms (x{e50 / b50:.2f}, "
          f"{slope_per_hour(t, p50):+.2f} ms/hour), p99 {b99:.1f} -> {e99:.1f} ms (x{e99 / b99:.2f}, "
          f"{slope_per_hour(t, p99):+.1f} ms/hour){'' if lat_ok else '  GREW'}")
    print(f"samples lost on lossless subscriptions: {lost} (newest-only rings dropped {ring} older ones, by "
          f"design); the whole stack used {total_cores:.2f} cores; "
          f"recorded {recorded_bytes / 1e6:.1f} MB ({recorded_bytes / 1e6 / max(elapsed / 3600, 1e-9):.0f} MB/hour)")
    print("verdict: " + ("flat" if flat else "NOT flat"))
    flat &= lost == 0
    out.update(latency_ms={"p50_start": b50, "p50_end": e50, "p99_start": b99, "p99_end": e99}, lost=lost,
               ring_dropped=ring,
               cores=round(total_cores, 3), recorded_mb=round(recorded_bytes / 1e6, 1), flat=bool(flat))
    return out


if __name__ == "__main__":
    sys.exit(main())
