"""The live system on localhost: latency from scalp to robot, samples lost, CPU used (issue 5).

Runs, in one command:

1. **Baseline**, before and after the pipeline: a pure-Zenoh relay chain of the pipeline's topology (``bench_zenoh.run_chain``: a
   publisher, three relays and a subscriber, peers through one router, as ``neurogaze up`` starts
   the services), 500 one-sample 32-channel EEG messages a second; latency from the publisher's
   acquisition stamp to the subscriber.
2. **The pipeline**: a router and the five services (acquisition, preprocessing, decoder,
   controller, simulator) as ``neurogaze up`` starts them, and ``neurogaze session``: a calibration
   of ``--calibration-seconds``, the fit, then a test phase of ``--minutes`` decoding live at 500 Hz.
   From the services' health at the end:

   * latency from an EEG sample leaving acquisition to the joint command reaching the simulator
     (``robot/command`` at the simulator, acquisition stamp to receipt, over the last
     ``--minutes`` of commands: the health window is sized to it), and per hop;
   * samples lost on the lossless streams (sequence gaps at each receiver, whole run) and the
     session's own end-to-end count of samples missing from its windows;
   * CPU used by the whole stack during the test phase: the router's and services' CPU time
     (``/proc/<pid>/stat`` utime + stime) over wall time, in cores; the session process separately.

Targets: p50 under 1.5 ms, p99 under 5 ms, zero lost, under one core.  Latency excludes the
filters' own group delay (a property of eq. 1, not of the system).  The machine's own stalls show in
p99 (``shared/reference/zenoh-mcap.md``): judge p50 and loss first, and the ratios to the baseline.

Usage: ``MUJOCO_GL=egl .venv/bin/python benchmarks/bench_live.py [--minutes 10]`` (default 0.5).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_zenoh import free_port, run_chain  # noqa: E402

SERVICES = ("acquisition", "preprocessing", "decoder", "controller", "simulator")
RATE_HZ = 500.0
_TICK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of ``pid`` so far (s), from /proc/<pid>/stat; None once it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # The command name (field 2) may hold spaces: split after its closing parenthesis.
    fields = text.rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICK  # utime, stime: fields 14 and 15 of stat


class Stack:
    """A router and the five services on localhost, peers through the router (as ``neurogaze up``)."""

    def __init__(self, logs: Path, health_window: int, view: bool, realtime_priority: int = 0) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.logs = logs
        py = sys.executable
        common = ["--mode", "peer", "--connect", self.endpoint, "--set", f"service.health_window={health_window}",
                  "--set", f"service.realtime_priority={realtime_priority}"]
        self.commands = {"router": [py, "-m", "services.cli", "router", "--listen", self.endpoint]}
        for name in SERVICES:
            self.commands[name] = [py, "-m", f"services.{name}", *common]
        self.view_port = free_port() if view else 0
        if view:
            self.commands["liveview"] = [py, "-m", "services.liveview", *common, "--port", str(self.view_port)]
        self.procs: dict[str, subprocess.Popen] = {}
        self._files: list[Any] = []

    def start(self) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("NEUROGAZE_")}
        env.setdefault("MUJOCO_GL", "egl")
        for name, cmd in self.commands.items():
            log = open(self.logs / f"{name}.log", "w")
            self._files.append(log)
            self.procs[name] = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=log)

    def cpu(self) -> dict[str, float | None]:
        return {name: cpu_seconds(p.pid) for name, p in self.procs.items()}

    def stop(self) -> dict[str, int]:
        for name in [n for n in self.procs if n != "router"] + ["router"]:
            p = self.procs[name]
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        codes = {}
        for name, p in self.procs.items():
            try:
                codes[name] = p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = p.wait()
        for f in self._files:
            f.close()
        return codes


def watch_everything(port: int, stop: threading.Event) -> threading.Thread:
    """A Foxglove WebSocket client subscribed to every channel of the live view, reading all it sends
    (what a person watching costs the live view), until ``stop``."""
    import asyncio

    import websockets

    async def client() -> None:
        deadline = time.monotonic() + 60
        while True:  # the live view may not listen yet
            try:
                ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"])
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.5)
        async with ws:
            next_id = 0
            while not stop.is_set():
                try:
                    msg = await asyncio.wait_for(ws.recv(), 0.5)
                except asyncio.TimeoutError:
                    continue
                if isinstance(msg, str) and json.loads(msg).get("op") == "advertise":
                    chans = json.loads(msg)["channels"]
                    subs = [{"id": next_id + i, "channelId": c["id"]} for i, c in enumerate(chans)]
                    next_id += len(subs)
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    thread = threading.Thread(target=lambda: asyncio.run(client()), daemon=True)
    thread.start()
    return thread


def health(endpoint: str) -> dict[str, Any]:
    """Every service's health, by stream key suffix and direction."""
    from shared.service import Service, load_config, query_health, wait_for_services

    config = load_config(overrides={"zenoh.mode": "peer", "zenoh.connect": [endpoint], "log.level": "warning"},
                         environ={})
    out: dict[str, Any] = {}
    with Service("bench-live", config) as svc:
        # A get right after a session opens can find no route yet (zenoh#2516): the tokens first.
        wait_for_services(svc.session, svc.site, SERVICES, timeout=30.0)
        for name in SERVICES:
            h = query_health(svc.session, svc.site, name, timeout=10.0)
            out[name] = {
                "pid": h.pid,
                "streams": {(s.key.split("/", 2)[2], "in" if s.direction == 2 else "out"): s for s in h.streams},
                "counters": {c.name: c.value for c in h.counters},
            }
    return out


def run_pipeline(minutes: float, calibration_s: float, view: bool, logs: Path,
                 realtime_priority: int = 0) -> dict[str, Any]:
    test_s = minutes * 60.0
    stack = Stack(logs, health_window=max(int(test_s * RATE_HZ), 4096), view=view, realtime_priority=realtime_priority)
    stack.start()
    report: dict[str, Any] = {}
    stop_watching = threading.Event()
    if view:
        watch_everything(stack.view_port, stop_watching)
    try:
        cmd = [sys.executable, "-m", "services.cli", "session", "--mode", "peer", "--connect", stack.endpoint,
               "--calibration-seconds", str(calibration_s), "--test-seconds", str(test_s), "--json", "--timeout", "90"]
        out_file = open(logs / "session.out", "w+")
        session = subprocess.Popen(cmd, cwd=ROOT, stdout=out_file, stderr=subprocess.PIPE, text=True,
                                   env={k: v for k, v in os.environ.items() if not k.startswith("NEUROGAZE_")})
        marks: dict[str, Any] = {}
        session_cpu: list[float] = []
        test_started = threading.Event()

        def follow_progress() -> None:
            assert session.stderr is not None
            for line in session.stderr:
                marks.setdefault("stderr", []).append(line)
                if "test phase" in line and not test_started.is_set():
                    marks["t0"], marks["cpu0"] = time.monotonic(), stack.cpu()
                    marks["session_cpu0"] = cpu_seconds(session.pid)
                    test_started.set()
                    print(f"  test phase started; {test_s:g} s of live decoding", flush=True)

        def sample_session_cpu() -> None:  # its /proc entry goes with it: keep the last reading
            while session.poll() is None:
                value = cpu_seconds(session.pid)
                if value is not None:
                    session_cpu.append(value)
                time.sleep(0.5)

        follower = threading.Thread(target=follow_progress, daemon=True)
        follower.start()
        threading.Thread(target=sample_session_cpu, daemon=True).start()
        session.wait(timeout=calibration_s + test_s + 300)
        t1, cpu1 = time.monotonic(), stack.cpu()
        follower.join(10)
        out_file.seek(0)
        out = out_file.read()
        out_file.close()
        if session.returncode != 0 or not out.strip():
            raise RuntimeError(f"session failed ({session.returncode}): {''.join(marks.get('stderr', []))[-3000:]}")
        report["session"] = json.loads(out.strip().splitlines()[-1])
        report["health"] = health(stack.endpoint)
        wall = t1 - marks["t0"]
        cpu = {n: (cpu1[n] - marks["cpu0"][n]) / wall for n in stack.procs
               if cpu1.get(n) is not None and marks["cpu0"].get(n) is not None}
        report["cpu_cores"] = cpu
        s0 = marks.get("session_cpu0")
        report["session_cores"] = ((session_cpu[-1] - s0) / wall) if session_cpu and s0 is not None else float("nan")
        report["wall_s"] = wall
    finally:
        stop_watching.set()
        report["exit_codes"] = stack.stop()
    return report


def _stream(h: dict[str, Any], service: str, key: str, direction: str) -> Any:
    return h[service]["streams"].get((key, direction))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=0.5,
                        help="length of the live test phase (the issue's figure: --minutes 10; default 0.5)")
    parser.add_argument("--calibration-seconds", type=float, default=60.0,
                        help="calibration before it (default 60, two recordings of 30 s: enough for fit's acceptance rule)")
    parser.add_argument("--baseline-minutes", type=float, default=None,
                        help="length of the pure-Zenoh baseline (default: --minutes, at most 2)")
    parser.add_argument("--view", action="store_true",
                        help="run the live view beside the services, watched by a Foxglove client of this process "
                             "subscribed to every topic (a person watching)")
    parser.add_argument("--keep-logs", metavar="DIR", help="keep the services' logs in DIR")
    parser.add_argument("--realtime-priority", type=int, default=0, metavar="N",
                        help="run the five services under SCHED_FIFO at N ([service] realtime_priority; "
                             "needs root or CAP_SYS_NICE; default 0: the ordinary scheduler)")
    args = parser.parse_args(argv)
    if args.minutes <= 0 or args.calibration_seconds <= 0:
        parser.error("--minutes and --calibration-seconds must be positive")
    base_min = args.baseline_minutes if args.baseline_minutes is not None else min(args.minutes, 2.0)

    n_base = int(base_min * 60 * RATE_HZ)

    def baseline(when: str) -> dict[str, Any]:
        print(f"baseline ({when}): pure-Zenoh chain pub -> 3 relays -> sub, peers through one router, "
              f"500 Hz for {base_min * 60:g} s", flush=True)
        c = run_chain(n_base, RATE_HZ, 3, "peer")
        print(f"  sent {c['sent']}  received {c['received']}  missing {c['missing']}  "
              f"end-to-end p50 {c['acq_latency_p50_ms']:.3f} ms  p99 {c['acq_latency_p99_ms']:.3f} ms", flush=True)
        return c

    # The baseline runs before and after the pipeline: on a shared machine the load can change in
    # between, and two readings bracket what the pipeline met.
    before = baseline("before")

    print(f"\npipeline: router + {', '.join(SERVICES)}{' + liveview' if args.view else ''}; "
          f"session with {args.calibration_seconds:g} s calibration, {args.minutes * 60:g} s test", flush=True)
    logs = Path(args.keep_logs) if args.keep_logs else Path(tempfile.mkdtemp(prefix="bench_live_"))
    logs.mkdir(parents=True, exist_ok=True)
    r = run_pipeline(args.minutes, args.calibration_seconds, args.view, logs, args.realtime_priority)
    h = r["health"]
    print()
    after = baseline("after")
    chain = {k: (before[k] + after[k]) / 2 for k in ("acq_latency_p50_ms", "acq_latency_p99_ms")}

    cmd = _stream(h, "simulator", "robot/command", "in")
    p50, p99 = cmd.acq_latency_p50_ms, cmd.acq_latency_p99_ms
    print(f"\nlatency, EEG sample leaving acquisition -> joint command at the simulator "
          f"(last {min(cmd.messages, int(args.minutes * 60 * RATE_HZ))} commands):")
    print(f"  pipeline  p50 {p50:7.3f} ms   p99 {p99:8.3f} ms")
    print(f"  baseline  p50 {chain['acq_latency_p50_ms']:7.3f} ms   p99 {chain['acq_latency_p99_ms']:8.3f} ms   "
          "(pure Zenoh, same topology; mean of before and after)")
    print(f"  ratio     p50 {p50 / chain['acq_latency_p50_ms']:7.2f} x    p99 {p99 / chain['acq_latency_p99_ms']:8.2f} x")
    print("  per hop (acquisition stamp -> receipt, p50 / p99 ms; last hop = publisher's send -> receipt;"
          " handler = receipt -> the handler's return, what was published on the way included):")
    for key, svc in (("eeg/raw", "preprocessing"), ("features", "decoder"), ("decoder/position", "controller"),
                     ("robot/command", "simulator")):
        s = _stream(h, svc, key, "in")
        print(f"    {key:<18} at {svc:<14} {s.acq_latency_p50_ms:7.3f} / {s.acq_latency_p99_ms:8.3f}   "
              f"(last hop {s.latency_p50_ms:.3f} / {s.latency_p99_ms:.3f}; "
              f"handler {s.handler_p50_ms:.3f} / {s.handler_p99_ms:.3f})")

    print("\nsamples lost at 500 Hz (lossless streams, sequence gaps at the receiver over the whole run; counts are"
          " read one service after another while the streams flow):")
    total_lost = 0
    for key, pub, sub in (("eeg/raw", "acquisition", "preprocessing"), ("tracker/raw", "acquisition", "preprocessing"),
                          ("features", "preprocessing", "decoder"), ("decoder/position", "decoder", "controller"),
                          ("robot/command", "controller", "simulator")):
        sent, got = _stream(h, pub, key, "out"), _stream(h, sub, key, "in")
        total_lost += got.lost
        print(f"  {key:<18} sent {sent.messages:>8}  received {got.messages:>8}  lost {got.lost}  malformed {got.malformed}")
    # Newest-only at the controller (a ring of one, read at each command): what a newer state
    # replaced is superseded by design; anything lost would still count.
    sent, got = _stream(h, "simulator", "robot/joint_state", "out"), _stream(h, "controller", "robot/joint_state", "in")
    total_lost += got.lost
    print(f"  {'robot/joint_state':<18} sent {sent.messages:>8}  read     {got.messages:>8}  superseded {got.superseded}"
          f"  lost {got.lost}  malformed {got.malformed}   (newest only, read at each command)")
    test = r["session"]["test"]
    trials = r["session"]["calibration"]["trials"]
    missing = test["missing"] + sum(t["missing"] for t in trials)
    print(f"  end to end, the session's windows: {test['samples']} test samples decoded, "
          f"{missing} missing (calibration {[t['missing'] for t in trials]}, test {test['missing']})")

    cores = r["cpu_cores"]
    stack_cores = sum(cores.values())
    print(f"\nCPU during the test phase ({r['wall_s']:.0f} s wall), cores (CPU time / wall time):")
    for name, c in cores.items():
        print(f"  {name:<14} {c:6.3f}")
    print(f"  {'whole stack':<14} {stack_cores:6.3f}   (+ session process {r['session_cores']:.3f}: it collects the "
          "raw streams to score the trial)")
    cc = ", ".join(f"{a} {test['cc'][a]:.3f}" for a in "xyz")
    rmse = ", ".join(f"{a} {test['rmse_cm'][a]:.2f}" for a in "xyz")
    print(f"\nmetrics of the trial: CC {cc}; RMSE (cm) {rmse}")
    base_missing = before["missing"] + after["missing"]
    print(f"baseline chains: {base_missing} missing of {before['sent'] + after['sent']}")
    targets = [("p50 < 1.5 ms", p50 < 1.5), ("p99 < 5 ms", p99 < 5.0), ("zero lost", total_lost == 0 and missing == 0),
               ("stack < 1 core", stack_cores < 1.0)]
    print("targets: " + "; ".join(f"{name}: {'met' if ok else 'NOT met'}" for name, ok in targets))
    print(f"exit codes: {r['exit_codes']}; logs in {logs}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
