"""Loss and latency between processes through the service shell, and the cost of our encoding.

Runs, on localhost, each between two processes (``python -m shared.service.probe``):

* 500 one-sample 32-channel EEG messages per second for ``--duration`` seconds (10 by default):
  our publisher (RELIABLE + BLOCK, express) vs a publisher with Zenoh's default QoS, peer to peer, with
  the subscriber's FIFO + worker policy; ours with the INLINE policy; ours through a router (clients);
* four hops at 500 Hz (pub -> 3 relays -> sub) through one router, as clients and as peers: the
  pure-Zenoh baseline for the pipeline's acquisition-to-simulator latency;
* a tight-loop burst of 20,000 messages, with a consumer that keeps up and one doing 20 us of work
  per message, ours vs default;
* encode/decode of one message, against two baselines run in the same process: the bare protobuf
  calls (no checks, no stamping) and ``struct.pack``/``unpack`` of the same numbers (no schema).

Latency is publisher send time to receipt in the subscriber's handler, both stamped with
``time.time_ns()`` on this host.  The machine's own tail (stalls of tens of ms, see
``shared/reference/zenoh-mcap.md``) shows in p99; judge p50 and loss first.

Usage: ``python benchmarks/bench_zenoh.py [--duration 10] [--burst 20000]``
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from shared import messages  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _spawn(args: list[str]) -> subprocess.Popen[str]:
    env = {k: v for k, v in os.environ.items() if k != "NEUROGAZE_CONFIG"}
    return subprocess.Popen([sys.executable, *args], cwd=ROOT, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _wait_ready(proc: subprocess.Popen[str]) -> None:
    assert proc.stderr is not None
    for line in proc.stderr:
        if '"event": "ready"' in line:
            return
    raise RuntimeError(f"process exited before it was ready: {proc.args}")


def _report(proc: subprocess.Popen[str], timeout: float) -> dict[str, Any]:
    out, err = proc.communicate(timeout=timeout)
    if proc.returncode != 0 or not out.strip():
        raise RuntimeError(f"{proc.args} failed ({proc.returncode}): {err[-2000:]}")
    return json.loads(out.strip().splitlines()[-1])


def run_pair(count: int, rate_hz: float, publisher: str, policy: str = "fifo", work_us: float = 0.0,
             via_router: bool = False) -> dict[str, Any]:
    """One publisher process to one subscriber process; the subscriber's report."""
    port = free_port()
    router = None
    if via_router:
        router = _spawn(["-m", "services.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"])
        _wait_ready(router)
        sub_net = pub_net = ["--mode", "client", "--connect", f"tcp/127.0.0.1:{port}"]
    else:
        sub_net, pub_net = ["--listen", f"tcp/127.0.0.1:{port}"], ["--connect", f"tcp/127.0.0.1:{port}"]
    probe = ["-m", "shared.service.probe"]
    try:
        sub = _spawn([*probe, "sub", *sub_net, "--policy", policy, "--work-us", str(work_us),
                      "--set", f"service.health_window={max(count, 2)}"])
        _wait_ready(sub)
        pub = _spawn([*probe, "pub", *pub_net, "--count", str(count), "--rate-hz", str(rate_hz),
                      "--publisher", publisher, "--wait-for", "probe-sub"])
        timeout = 60 + (count / rate_hz if rate_hz else 0)
        report = _report(sub, timeout)
        pub_report = _report(pub, 60)
        report["pub_rate_hz"] = pub_report["rate_hz"]
        return report
    finally:
        if router is not None:
            router.terminate()
            router.communicate(timeout=20)


def run_chain(count: int, rate_hz: float, relays: int, mode: str) -> dict[str, Any]:
    """pub -> relay x ``relays`` -> sub, every process joined through one router (as clients, or as
    peers that use it as a rendezvous and then talk directly); the final subscriber's report, whose
    acquisition latency is the whole chain's."""
    port = free_port()
    router = _spawn(["-m", "services.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"])
    _wait_ready(router)
    net = ["--mode", mode, "--connect", f"tcp/127.0.0.1:{port}"]
    if mode == "peer":
        net += ["--listen", "tcp/127.0.0.1:0"]
    base = "neurogaze/lab1/bench/chain"
    probe = ["-m", "shared.service.probe"]
    procs = []
    try:
        sub = _spawn([*probe, "sub", *net, "--key", f"{base}/{relays + 1}",
                      "--set", f"service.health_window={max(count, 2)}"])
        _wait_ready(sub)
        downstream = "probe-sub"
        for i in range(relays, 0, -1):  # from the end of the chain, so each waits for the next
            relay = _spawn([*probe, "relay", *net, "--name", f"relay{i}", "--key", f"{base}/{i}",
                            "--out-key", f"{base}/{i + 1}", "--wait-for", downstream])
            _wait_ready(relay)
            procs.append(relay)
            downstream = f"relay{i}"
        pub = _spawn([*probe, "pub", *net, "--key", f"{base}/1", "--count", str(count),
                      "--rate-hz", str(rate_hz), "--wait-for", downstream])
        procs.append(pub)
        report = _report(sub, 60 + count / rate_hz)
        for proc in procs:
            _report(proc, 60)
        return report
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
        router.terminate()
        router.communicate(timeout=20)


def _timeit(fn, n: int) -> float:
    """Median over 5 rounds of the mean time per call, in microseconds."""
    for _ in range(min(n, 2000)):
        fn()
    rounds = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        rounds.append((time.perf_counter() - t0) / n * 1e6)
    return float(np.median(rounds))


def bench_codec(n: int = 20000) -> list[tuple[str, float]]:
    values = np.linspace(-50, 50, 32)
    as_list = values.tolist()
    now = time.time_ns()

    def ours_encode() -> bytes:  # what a publisher does per message, stamping included
        msg = messages.EegBlock()
        h = msg.header
        h.seq, h.sample_index, h.acq_time_ns, h.send_time_ns, h.publisher_id = 1, 2, now, now, 99
        msg.n_channels = 32
        msg.data_uv.extend(as_list)
        return messages.encode(msg)

    def ours_from_numpy() -> bytes:
        return messages.encode(messages.sample_block(messages.EegBlock, values, sample_index=2, acq_time_ns=now))

    payload = ours_encode()
    template = messages.decode(messages.EegBlock, payload)

    def ours_decode() -> Any:
        return messages.decode(messages.EegBlock, payload)

    def ours_decode_array() -> Any:
        return messages.block_array(messages.decode(messages.EegBlock, payload))

    def bare_encode() -> bytes:
        return template.SerializeToString()

    def bare_decode() -> Any:
        return messages.EegBlock.FromString(payload)

    fmt = struct.Struct("<QQqqQI32d")
    packed = fmt.pack(1, 2, now, now, 99, 32, *as_list)

    def struct_encode() -> bytes:
        return fmt.pack(1, 2, now, now, 99, 32, *as_list)

    def struct_decode() -> Any:
        return fmt.unpack(packed)

    # (name, time, is an encode) -- encodes are compared with struct.pack, decodes with struct.unpack
    rows = [
        ("struct.pack (baseline, no schema)", _timeit(struct_encode, n), True),
        ("struct.unpack (baseline, no schema)", _timeit(struct_decode, n), False),
        ("protobuf SerializeToString only", _timeit(bare_encode, n), True),
        ("protobuf ParseFromString only", _timeit(bare_decode, n), False),
        ("ours: fill + stamp + encode", _timeit(ours_encode, n), True),
        ("ours: sample_block(numpy) + encode", _timeit(ours_from_numpy, n), True),
        ("ours: decode (checks included)", _timeit(ours_decode, n), False),
        ("ours: decode + block_array", _timeit(ours_decode_array, n), False),
    ]
    print(f"\nencode/decode of one 32-channel EEG sample ({len(payload)} bytes protobuf, "
          f"{len(packed)} bytes struct), microseconds per call, median of 5 rounds:")
    base_enc, base_dec = rows[0][1], rows[1][1]
    for name, us, is_encode in rows:
        base, what = (base_enc, "struct.pack") if is_encode else (base_dec, "struct.unpack")
        print(f"  {name:38s} {us:6.2f} us   ({us / base:4.1f}x {what})")
    enc, dec = rows[4][1], rows[6][1]
    print(f"  encode + decode round trip (ours): {enc + dec:.2f} us")
    return [(name, us) for name, us, _ in rows]


def _line(name: str, r: dict[str, Any]) -> str:
    return (f"  {name:38s} sent {r['sent']:6d}  received {r['received']:6d}  missing {r['missing']:5d}  "
            f"p50 {r['latency_p50_ms']:7.3f} ms  p99 {r['latency_p99_ms']:8.3f} ms  "
            f"max {r['latency_max_ms']:8.2f} ms")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per 500 Hz run (default 10)")
    parser.add_argument("--burst", type=int, default=20000, help="messages per tight-loop burst")
    args = parser.parse_args(argv)
    n_rate = int(500 * args.duration)

    bench_codec()

    print(f"\n500 Hz for {args.duration:g} s, one-sample 32-channel EEG, process to process on localhost:")
    runs = [
        ("ours, peer, fifo", dict(publisher="lossless")),
        ("zenoh default QoS, peer, fifo", dict(publisher="default")),
        ("ours, peer, inline handler", dict(publisher="lossless", policy="inline")),
        ("ours, through a router, fifo", dict(publisher="lossless", via_router=True)),
    ]
    results = {}
    for name, kw in runs:
        results[name] = run_pair(n_rate, 500.0, **kw)
        print(_line(name, results[name]), flush=True)
    ours, default = results["ours, peer, fifo"], results["zenoh default QoS, peer, fifo"]
    print(f"  p50 ours / default: {ours['latency_p50_ms'] / default['latency_p50_ms']:.2f}; "
          f"inline / fifo: {results['ours, peer, inline handler']['latency_p50_ms'] / ours['latency_p50_ms']:.2f}; "
          f"router / peer: {results['ours, through a router, fifo']['latency_p50_ms'] / ours['latency_p50_ms']:.2f}")

    print(f"\nfour hops at 500 Hz for {args.duration:g} s: pub -> 3 relays -> sub, acquisition stamp to the end "
          "(the pure-Zenoh baseline of acquisition -> preprocessing -> decoder -> controller -> simulator):")
    for mode in ("client", "peer"):
        r = run_chain(n_rate, 500.0, 3, mode)
        print(f"  {mode + 's, one router':38s} sent {r['sent']:6d}  received {r['received']:6d}  "
              f"missing {r['missing']:5d}  end-to-end p50 {r['acq_latency_p50_ms']:6.3f} ms  "
              f"p99 {r['acq_latency_p99_ms']:7.3f} ms  (last hop p50 {r['latency_p50_ms']:.3f} ms)", flush=True)

    print(f"\ntight loop of {args.burst} messages (publisher puts as fast as it can):")
    for work in (0.0, 20.0):
        for publisher in ("lossless", "default"):
            r = run_pair(args.burst, 0.0, publisher, work_us=work)
            label = f"{'ours' if publisher == 'lossless' else 'zenoh default'}, consumer {work:g} us/msg"
            print(_line(label, r) + f"  put rate {r['pub_rate_hz']:8.0f}/s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
