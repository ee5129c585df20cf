"""A reader of a lossless stream that cannot keep up: what it costs the others, and what it loses.

A router, our lossless probe publisher (reliable + block, ``shared.service.probe pub``) of one-sample
EEG messages at 500 Hz for ``--seconds``, and two readers (``tests/faults/witness.py``): a fast one
and one that sleeps ``--slow-us`` per message on a FIFO worker.  The run is made twice in one
command, first without the slow reader (the baseline), then with it; reported for each: the fast
reader's worst message age per half second (its p50 and max over the run), the publisher's achieved
rate and the fast reader's sequence gaps, and, with the slow reader, how many messages it took and
how many it lost (sequence gaps) once it had drained everything queued for it.

Usage: ``.venv/bin/python benchmarks/bench_slow_consumer.py [--seconds 60] [--slow-us 20000]``.
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Reader:
    """A witness process whose stdout lines are kept as they come."""

    def __init__(self, name: str, endpoint: str, slow_us: float) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tests.faults.witness", "--name", name, "--keys", "eeg/raw", "--window-ms", "500",
             "--slow-us", str(slow_us), "--mode", "client", "--connect", endpoint],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        self.lines: list[str] = []
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)

    def windows(self) -> list[dict[str, Any]]:
        return [json.loads(l)["eeg/raw"] for l in list(self.lines) if l.startswith('{"witness"')]

    def stop(self) -> dict[str, Any]:
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(120)
        self.thread.join(10)
        final = [json.loads(l)["final"] for l in self.lines if l.startswith('{"final"')]
        return next(iter(final[0].values())) if final else {}


def run(seconds: float, slow_us: float) -> dict[str, Any]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", endpoint], cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.5)  # the readers' connect timeout is 10 s; give the router a head start
        fast = Reader("fast", endpoint, 0)
        slow = Reader("slow", endpoint, slow_us) if slow_us else None
        time.sleep(3.0)  # both subscribed before the first message (their imports take ~2 s)
        t0 = time.monotonic()
        pub = subprocess.run([sys.executable, "-m", "shared.service.probe", "pub", "--count", str(int(seconds * 500)),
                              "--rate-hz", "500", "--mode", "client", "--connect", endpoint],
                             cwd=ROOT, capture_output=True, text=True, timeout=seconds * 10 + 120)
        published = json.loads(pub.stdout.strip().splitlines()[-1])
        out: dict[str, Any] = {"publish_s": round(time.monotonic() - t0, 1), "rate_hz": round(published["rate_hz"], 1)}
        slow_counts: dict[str, Any] = {}
        if slow is not None:
            quiet = 0  # drained: no message handled for three windows in a row
            while quiet < 3:
                time.sleep(0.5)
                ws = slow.windows()
                quiet = quiet + 1 if ws and ws[-1]["n"] == 0 else 0
            slow_counts = slow.stop()
        fw = [w for w in fast.windows() if w["n"]]
        fast_counts = fast.stop()
        ages = np.array([w["max_lat_ms"] for w in fw])
        out.update(fast_age_p50_ms=round(float(np.median(ages)), 1), fast_age_max_ms=round(float(ages.max()), 1),
                   fast_windows_over_1s=int((ages > 1000).sum()), fast_messages=fast_counts.get("messages"),
                   fast_lost=fast_counts.get("lost"))
        if slow is not None:
            out.update(slow_messages=slow_counts.get("messages"), slow_lost=slow_counts.get("lost"))
        return out
    finally:
        router.send_signal(signal.SIGTERM)
        router.wait(20)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="seconds of publishing (default 60)")
    parser.add_argument("--slow-us", type=float, default=20000.0, help="the slow reader's time per message")
    args = parser.parse_args(argv)
    base = run(args.seconds, 0)
    print(f"baseline (no slow reader): {json.dumps(base)}", flush=True)
    slow = run(args.seconds, args.slow_us)
    print(f"with a reader at {args.slow_us / 1000:g} ms/message: {json.dumps(slow)}", flush=True)
    print(f"fast reader's worst age: x{slow['fast_age_max_ms'] / max(base['fast_age_max_ms'], 0.1):.0f} the baseline "
          f"({base['fast_age_max_ms']} -> {slow['fast_age_max_ms']} ms), it lost {slow['fast_lost']} (baseline "
          f"{base['fast_lost']}); publisher at {slow['rate_hz']} Hz; the slow "
          f"reader took {slow['slow_messages']} of {int(args.seconds * 500)} and lost {slow['slow_lost']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
