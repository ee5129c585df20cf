"""The data lake's speed: recorder throughput and CPU, bytes per hour, indexing, the drift query.

Targets (issue 6): the recorder keeps up with 10x real time of a full session's streams, using
under 10 % of a core at 1x; indexing 1,000 sessions takes under a minute; the drift query over
10,000 sessions answers in under 200 ms.  Every figure is printed beside a baseline run in the same
command (the machines here are noisy):

A. **In process** (no bus): a full session's streams (EEG 32 ch, EMG 5, features, decoded
   position, robot target, joint command, joint state, end-effector state: eight streams of one
   sample per message at 500 Hz, and the tracker (3) in 20 ms blocks of 10 samples, as acquisition
   sends it: 4,050 messages per second of session) pre-encoded, fed to :class:`Recorder.on_sample`;
   baselines: ``messages.decode`` alone, and the bare ``mcap`` writer alone, on the same payloads.
   Gives the throughput as a multiple of real time, and the file's bytes per hour of session.
B. **Live** (real Zenoh, the real CLI): the recorder process records those streams published at 1x
   and at 10x real time by this process (raw lossless publishers of pre-encoded payloads); its CPU
   time (``/proc/<pid>/stat``) per second of wall time, against a bare Zenoh subscriber process that
   only counts the same messages; and the file's message count against what was sent.
C. **Indexing**: ``Catalog.index(rebuild=True)`` of N generated session files, against reading their
   summaries alone (``read_summary``).
D. **Drift query** over 10x the indexed sessions (rows replicated in SQL with shifted ids and
   times), ``drift_trend`` and ``drift_monthly``, median of 20 runs, against ``count(*)`` of the
   evaluations.

Usage: ``python benchmarks/bench_recorder.py [--seconds 20] [--live-seconds 20] [--sessions 1000]``
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from shared import keys, messages  # noqa: E402
from shared.service.config import load_config  # noqa: E402
from storage.catalog import Catalog  # noqa: E402
from storage.lake import Lake  # noqa: E402
from storage.mcap_reader import read_summary, verify_file  # noqa: E402
from storage.recorder import Recorder, RecorderOptions  # noqa: E402
from tests.storage.lake_helpers import (  # noqa: E402
    MONTH_NS, Stamper, event, model_announcement, record_evaluated_session)

RATE = 500.0
STREAMS = ("eeg/raw", "emg/raw", "tracker/raw", "features", "decoder/position", "robot/target",
           "robot/command", "robot/joint_state", "robot/ee_state")
CLK_TCK = os.sysconf("SC_CLK_TCK")
_ZENOH_RUNTIME = str(load_config().section("service")["zenoh_runtime"])
TRACKER_BLOCK = 10  # tracker samples per message (acquisition sends 20 ms source blocks)


def session_payloads(seconds: float, site: str, session_id: str, t0: int) -> list[tuple[str, bytes]]:
    """(key, payload) of every message of ``seconds`` of a full session, in publishing order."""
    st = Stamper(site)
    rng = np.random.default_rng(1)
    out = [st.payload("session/events", event(messages.EventKind.SESSION_START, session_id, t0, subject="B",
                                              experiment="I"))]
    n = int(seconds * RATE)
    eeg = rng.standard_normal((n, 32)) * 20.0 + rng.uniform(-3e4, 3e4, 32)  # raw offsets, tens of mV
    for i in range(n):
        t = t0 + int(i * 1e9 / RATE)
        v = float(np.sin(i / 80.0))
        msgs = {
            "eeg/raw": messages.sample_block(messages.EegBlock, eeg[i], sample_index=i, acq_time_ns=t, session_id=session_id),
            "emg/raw": messages.sample_block(messages.EmgBlock, rng.standard_normal(5) * 30, sample_index=i, acq_time_ns=t),
            # As acquisition sends it: one 20 ms block of 10 samples every 10th index.
            "tracker/raw": (messages.sample_block(messages.TrackerBlock, [[0.3 + 0.1 * v, 0.02 * v, 0.1]] * TRACKER_BLOCK,
                                                  sample_index=i, acq_time_ns=t) if i % TRACKER_BLOCK == 0 else None),
            "features": messages.features_message(rng.standard_normal(4), [v, 0.1 * v, -v], sample_index=i, acq_time_ns=t),
            "decoder/position": messages.DecodedPosition(x_m=0.3 + 0.1 * v, y_m=0.02, z_m=0.1, y=[v, 0.1, -v], model_version="0123456789abcdef"),
            "robot/target": messages.RobotTarget(x_m=0.5, y_m=0.1 * v, z_m=0.6),
            "robot/command": messages.JointCommand(velocity_rad_s=(rng.standard_normal(7) * 0.01).tolist()),
            "robot/joint_state": messages.JointState(position_rad=(rng.standard_normal(7)).tolist(),
                                                     velocity_rad_s=(rng.standard_normal(7) * 0.01).tolist(), sim_time_ns=t),
            "robot/ee_state": messages.EndEffectorState(x_m=0.5, y_m=0.1 * v, z_m=0.6, qw=1.0, sim_time_ns=t),
        }
        for stream in STREAMS:
            msg = msgs[stream]
            if msg is None:
                continue
            if not msg.header.acq_time_ns:
                msg.header.sample_index, msg.header.acq_time_ns = i, t
            out.append(st.payload(stream, msg))
    return out


def timed(fn: Any) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


# --- A: in process --------------------------------------------------------------------------------


def bench_in_process(seconds: float, work: Path) -> dict[str, Any]:
    from mcap.writer import CompressionType, Writer

    payloads = session_payloads(seconds, "lab1", "bench", time.time_ns())
    n = len(payloads)
    per_second = n / seconds
    routes = {keys.key("lab1", row.stream): messages.message_type(row.message) for row in keys.STREAMS}

    def decode_only() -> None:
        decode = messages.decode
        for key, payload in payloads:
            decode(routes[key], payload)

    def bare_mcap() -> None:
        with open(work / "bare.mcap", "wb") as f:
            w = Writer(f, chunk_size=1 << 20, compression=CompressionType.ZSTD)
            w.start()
            sid = w.register_schema("x", "protobuf", messages.file_descriptor_set())
            ids = {k: w.register_channel(k, "protobuf", sid) for k in routes}
            t = 0
            for key, payload in payloads:
                t += 1
                w.add_message(ids[key], t, payload, t, t)
            w.finish()

    lake = Lake(work / "lake_a")
    recorder = Recorder(lake, "lab1", RecorderOptions(fsync=True), session_id="bench", subject="B")
    recorder.start()

    def ours() -> None:
        on_sample = recorder.on_sample
        now = time.time_ns()
        for key, payload in payloads:
            on_sample(key, payload, now)

    t_decode, t_bare, t_ours = timed(decode_only), timed(bare_mcap), timed(ours)
    path = recorder.close()
    assert path is not None
    size = path.stat().st_size
    raw = sum(len(p) for _, p in payloads)
    check = verify_file(path)
    assert check.messages == n, (check.messages, n)
    return {
        "messages": n, "session_s": seconds, "messages_per_session_s": per_second,
        "us_per_message": {"decode_only": t_decode / n * 1e6, "bare_mcap_writer": t_bare / n * 1e6,
                           "recorder": t_ours / n * 1e6},
        "x_real_time": {"decode_only": n / t_decode / per_second, "bare_mcap_writer": n / t_bare / per_second,
                        "recorder": n / t_ours / per_second},
        "core_share_at_1x": t_ours / seconds,
        "bytes_per_hour": size / seconds * 3600, "payload_bytes_per_hour": raw / seconds * 3600,
        "compression_ratio": raw / size, "chunks": read_summary(path).chunks,
    }


# --- B: live ------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime


_BARE_SUBSCRIBER = """
import sys, threading, zenoh, json
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"'); conf.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
conf.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(conf)
sub = s.declare_subscriber(sys.argv[2] + "/**", zenoh.handlers.FifoChannel(8192))
ch = sub.handler
n = 0
print("ready", flush=True)
def stop(*_):
    sub.undeclare()
import signal; signal.signal(signal.SIGTERM, stop)
while True:
    try:
        sample = ch.recv()
    except Exception:
        break
    sample.payload.to_bytes(); n += 1
print(n, flush=True)
s.close()
"""


class Load:
    """Raw lossless publishers (RELIABLE + BLOCK) of pre-encoded payloads, paced in 2 ms steps."""

    def __init__(self, endpoint: str, site: str) -> None:
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.pubs = {}
        for row in keys.STREAMS:
            key = keys.key(site, row.stream)
            self.pubs[key] = self.session.declare_publisher(
                key, reliability=zenoh.Reliability.RELIABLE, congestion_control=zenoh.CongestionControl.BLOCK,
                express=False)

    def wait_matching(self, keys_: list[str], timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        for key in keys_:
            while not self.pubs[key].matching_status.matching:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"nobody subscribed to {key}")
                time.sleep(0.01)

    def run(self, payloads: list[tuple[str, bytes]], speed: float) -> float:
        """Publish at ``speed`` x real time; returns the achieved multiple of real time."""
        per_step = len(STREAMS)  # one sample of every stream per 2 ms of session
        step_s = 1.0 / RATE / speed
        t0 = time.perf_counter()
        pubs = self.pubs
        for k in range(0, len(payloads), per_step):
            delay = t0 + (k // per_step) * step_s - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            for key, payload in payloads[k:k + per_step]:
                pubs[key].put(payload)
        elapsed = time.perf_counter() - t0
        return (len(payloads) / per_step / RATE) / elapsed

    def close(self) -> None:
        self.session.close()


def measure_process(cmd: list[str], ready: Any, load_payloads: list[tuple[str, bytes]], speed: float,
                    endpoint: str, site: str, stop: Any) -> dict[str, Any]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("NEUROGAZE_")}
    # Both the recorder and the bare subscriber run Zenoh with the services' runtime pools
    # ([service] zenoh_runtime), so the baseline is the same Zenoh.
    env.setdefault("ZENOH_RUNTIME", _ZENOH_RUNTIME)
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    lines: list[str] = []
    got_ready = threading.Event()

    def read(pipe: Any) -> None:
        for line in pipe:
            lines.append(line)
            if ready(line):
                got_ready.set()

    readers = [threading.Thread(target=read, args=(p,), daemon=True) for p in (proc.stdout, proc.stderr)]
    for r in readers:
        r.start()
    if not got_ready.wait(30):
        proc.kill()
        raise RuntimeError("process did not get ready:\n" + "".join(lines[-20:]))
    load = Load(endpoint, site)
    try:
        load.wait_matching([keys.key(site, s) for s in STREAMS])
        cpu0, wall0 = cpu_seconds(proc.pid), time.perf_counter()
        achieved = load.run(load_payloads, speed)
        # the subscriber may still be working through its queue: count its CPU until it is idle
        idle_since, last_cpu = time.perf_counter(), cpu_seconds(proc.pid)
        while time.perf_counter() - idle_since < 0.3:
            time.sleep(0.05)
            now_cpu = cpu_seconds(proc.pid)
            if now_cpu != last_cpu:
                idle_since, last_cpu = time.perf_counter(), now_cpu
        cpu, wall = cpu_seconds(proc.pid) - cpu0, time.perf_counter() - wall0 - 0.3
        stop(proc, load)
    finally:
        load.close()
    proc.wait(60)
    for r in readers:
        r.join(5)
    return {"cpu_s": cpu, "wall_s": wall, "core_share": cpu / wall, "achieved_x": achieved,
            "exit": proc.returncode, "output": lines}


def bench_live(seconds: float, work: Path) -> dict[str, Any]:
    site = "benchrec"
    out: dict[str, Any] = {}
    for speed in (1.0, 10.0):
        session_s = seconds if speed == 1.0 else seconds  # the same session, played 10x faster
        payloads = session_payloads(session_s, site, f"live{int(speed)}", time.time_ns())[1:]
        row: dict[str, Any] = {"messages": len(payloads)}
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"

        def stop_bare(proc: Any, _load: Any) -> None:
            proc.send_signal(signal.SIGTERM)

        bare = measure_process([sys.executable, "-c", _BARE_SUBSCRIBER, endpoint, f"neurogaze/{site}"],
                               lambda line: line.strip() == "ready", payloads, speed, endpoint, site, stop_bare)
        row["bare_subscriber"] = {k: bare[k] for k in ("core_share", "achieved_x")}
        row["bare_subscriber"]["received"] = int(bare["output"][-1]) if bare["output"] else 0

        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        lake = work / f"lake_live{int(speed)}"

        def stop_recorder(proc: Any, load: Any) -> None:
            end = messages.SessionEvent(kind=messages.EventKind.SESSION_END)
            end.header.session_id = f"live{int(speed)}"
            end.header.seq = 10**6
            load.pubs[keys.session_events(site)].put(messages.encode(end))

        rec = measure_process(
            [sys.executable, "-m", "services.cli", "recorder", "--lake", str(lake), "--site", site, "--listen", endpoint,
             "--session-id", f"live{int(speed)}", "--subject", "B", "--set", "recorder.index=false",
             "--set", "recorder.end_grace_s=0.2"],
            lambda line: '"event": "ready"' in line, payloads, speed, endpoint, site, stop_recorder)
        files = list(lake.rglob("*.mcap"))
        recorded = verify_file(files[0]).messages - 1 if files else 0  # minus the SESSION_END event
        row["recorder"] = {"core_share": rec["core_share"], "achieved_x": rec["achieved_x"], "exit": rec["exit"],
                           "recorded": recorded}
        out[f"{int(speed)}x"] = row
    return out


# --- C and D: catalog -------------------------------------------------------------------------------------


def bench_catalog(n_sessions: int, work: Path) -> dict[str, Any]:
    lake = Lake(work / "lake_c")
    t0 = 1_735_689_600 * 10**9
    rng = np.random.default_rng(5)
    generate_started = time.perf_counter()
    subjects = [chr(ord("A") + k) for k in range(10)]
    models = {s: model_announcement(f"model-{s}", s, t0, f"train-{s}") for s in subjects}
    for k in range(n_sessions):
        s = subjects[k % len(subjects)]
        t = t0 + int(rng.uniform(0, 18) * MONTH_NS)
        record_evaluated_session(lake, f"{s}-{k:05d}", s, ("I", "I*", "II", "III")[k % 4], t, models[s],
                                 float(rng.uniform(0.5, 0.9)), float(rng.uniform(2, 6)), samples=50)
    generated = time.perf_counter() - generate_started
    files = list(lake.files())
    t_summaries = timed(lambda: [read_summary(f) for f in files])
    with Catalog(lake.catalog) as catalog:
        t_index = timed(lambda: catalog.index(lake, rebuild=True))
        t_incremental = timed(lambda: catalog.index(lake))
    # D: ten times the sessions, replicated in SQL with shifted ids and times.
    import duckdb

    con = duckdb.connect(str(lake.catalog))
    for copy in range(1, 10):
        shift = f"INTERVAL {copy * 7} DAY"
        con.execute(f"INSERT INTO sessions SELECT session_id || '-c{copy}', subject, experiment, site, started_at + {shift}, "
                    f"ended_at + {shift}, duration_s, recordings, messages, bytes, lost, recovered, software_version "
                    "FROM sessions WHERE session_id NOT LIKE '%-c%'")
        con.execute(f"INSERT INTO evaluations SELECT path || '-c{copy}', session_id || '-c{copy}', phase, trial, "
                    "model_version, axis, cc, rmse_m FROM evaluations WHERE session_id NOT LIKE '%-c%'")
    n_total = con.execute("SELECT count(*) FROM sessions").fetchone()[0]
    con.close()
    with Catalog(lake.catalog, read_only=True) as catalog:
        def median_ms(sql: str) -> float:
            times = []
            for _ in range(20):
                t = time.perf_counter()
                catalog.query(sql)
                times.append(time.perf_counter() - t)
            return statistics.median(times) * 1e3

        baseline = median_ms("SELECT count(*) FROM evaluations")
        trend = median_ms("SELECT * FROM drift_trend")
        monthly = median_ms("SELECT * FROM drift_monthly")
        evaluations = catalog.query("SELECT count(*) FROM evaluations").rows[0][0]
    return {
        "sessions_indexed": len(files), "generate_s": generated, "read_summaries_s": t_summaries,
        "index_rebuild_s": t_index, "index_incremental_unchanged_s": t_incremental,
        "index_per_1000_s": t_index / len(files) * 1000, "drift_sessions": n_total, "drift_evaluations": evaluations,
        "query_ms": {"count_baseline": baseline, "drift_trend": trend, "drift_monthly": monthly},
    }


# --- E: what an hour of chunks costs in memory ------------------------------------------------------


def bench_summary_memory(work: Path, chunks: int = 3600) -> dict[str, Any]:
    """Memory a writer holds for the summary after ``chunks`` chunks (an hour at one a second) of every
    channel of a session: ours against ``mcap.writer.Writer`` (tracemalloc, after the first 10)."""
    import tracemalloc

    from mcap.writer import CompressionType, Writer

    from storage.mcap_writer import SessionWriter

    topics = [f"/{s}" for s in STREAMS] + ["/session/events", "/model/announce", "/eeg/info"]
    payload = b"\x0a\x02\x08\x01" + bytes(16)
    out: dict[str, Any] = {}

    def measure(name: str, add: Any, close_chunk: Any, finish: Any) -> None:
        tracemalloc.start()
        try:
            start = 0
            for k in range(chunks):
                for channel in range(len(topics)):
                    add(channel, k)
                close_chunk()
                if k == 9:
                    start = tracemalloc.get_traced_memory()[0]
            grown = tracemalloc.get_traced_memory()[0] - start
        finally:
            tracemalloc.stop()
        finish()
        out[name] = {"bytes_per_chunk": grown / (chunks - 10), "mb_per_hour": grown / (chunks - 10) * 3600 / 1e6}

    ours = SessionWriter(work / "mem_ours.mcap", fsync=False)
    ids = [ours.channel(t, messages.EegBlock) for t in topics]
    measure("ours", lambda c, k: ours.write(ids[c], payload, log_time_ns=k, publish_time_ns=k, sequence=k),
            ours.close_chunk, ours.finish)
    with open(work / "mem_mcap.mcap", "wb") as f:
        w = Writer(f, chunk_size=1 << 40, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema("x", "protobuf", messages.file_descriptor_set())
        cids = [w.register_channel(t, "protobuf", sid) for t in topics]
        measure("mcap_writer", lambda c, k: w.add_message(cids[c], k, payload, k, k), w.flush, w.finish)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="session length of the in-process run")
    parser.add_argument("--live-seconds", type=float, default=20.0, help="session length of the live runs")
    parser.add_argument("--sessions", type=int, default=1000, help="session files to index")
    parser.add_argument("--skip-live", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        a = bench_in_process(args.seconds, work)
        print(f"A. in process: {a['messages']} messages = {a['session_s']:g} s of a full session "
              f"({a['messages_per_session_s']:.0f} messages per second of session)")
        for name in ("decode_only", "bare_mcap_writer", "recorder"):
            print(f"   {name:18s} {a['us_per_message'][name]:6.1f} us/message = {a['x_real_time'][name]:6.1f} x real time")
        print(f"   recorder at 1x: {100 * a['core_share_at_1x']:.1f} % of a core (without the bus)")
        print(f"   file: {a['bytes_per_hour'] / 1e6:.0f} MB per hour of session ({a['payload_bytes_per_hour'] / 1e6:.0f} MB "
              f"of payloads, zstd {a['compression_ratio']:.2f}:1, {a['chunks']} chunks)")
        if not args.skip_live:
            b = bench_live(args.live_seconds, work)
            print(f"B. live over Zenoh (recorder process vs a bare counting subscriber process, same load):")
            for speed, row in b.items():
                r, s = row["recorder"], row["bare_subscriber"]
                print(f"   {speed:>3s}: load achieved {r['achieved_x']:.1f}x (to the bare one {s['achieved_x']:.1f}x); "
                      f"recorder {100 * r['core_share']:.1f} % of a core vs bare {100 * s['core_share']:.1f} % "
                      f"(ratio {r['core_share'] / max(s['core_share'], 1e-9):.2f}); "
                      f"recorded {r['recorded']} of {row['messages']} (exit {r['exit']}), bare received {s['received']}")
        c = bench_catalog(args.sessions, work)
        print(f"C. indexing {c['sessions_indexed']} session files: rebuild {c['index_rebuild_s']:.2f} s "
              f"(reading their summaries alone {c['read_summaries_s']:.2f} s; nothing changed: "
              f"{c['index_incremental_unchanged_s']:.3f} s)")
        q = c["query_ms"]
        print(f"D. drift over {c['drift_sessions']} sessions ({c['drift_evaluations']} evaluations): drift_trend "
              f"{q['drift_trend']:.1f} ms, drift_monthly {q['drift_monthly']:.1f} ms (count(*) baseline {q['count_baseline']:.1f} ms)")
        e = bench_summary_memory(work)
        print(f"E. memory held for the summary, per 1-s chunk of all {len(STREAMS) + 3} channels: ours "
              f"{e['ours']['bytes_per_chunk']:.0f} B ({e['ours']['mb_per_hour']:.2f} MB per hour of recording), "
              f"mcap.writer.Writer {e['mcap_writer']['bytes_per_chunk']:.0f} B ({e['mcap_writer']['mb_per_hour']:.2f} MB/hour)")
        print("targets:")
        print(f"   recorder keeps up with 10x (in process): {a['x_real_time']['recorder']:.1f}x "
              f"{'PASS' if a['x_real_time']['recorder'] >= 10 else 'FAIL'}")
        if not args.skip_live:
            r10, r1 = b["10x"]["recorder"], b["1x"]["recorder"]
            if r10["recorded"] != b["10x"]["messages"]:
                verdict = "FAIL"
            elif r10["achieved_x"] < 9.5:  # the publishing process, not the recorder, set the pace
                verdict = f"INCONCLUSIVE (the load reached {r10['achieved_x']:.1f}x; nothing lost)"
            else:
                verdict = "PASS"
            print(f"   live 10x, nothing lost: {verdict}; "
                  f"live 1x CPU {100 * r1['core_share']:.1f} % < 10 % {'PASS' if r1['core_share'] < 0.10 else 'FAIL'} "
                  f"(a bare Zenoh subscriber alone: {100 * b['1x']['bare_subscriber']['core_share']:.1f} %)")
        print(f"   index 1,000 sessions < 60 s: {c['index_per_1000_s']:.1f} s {'PASS' if c['index_per_1000_s'] < 60 else 'FAIL'}")
        print(f"   drift query over 10,000 sessions < 200 ms: {q['drift_trend']:.1f} ms "
              f"{'PASS' if q['drift_trend'] < 200 and c['drift_sessions'] >= 10 * c['sessions_indexed'] else 'FAIL'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
