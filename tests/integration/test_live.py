"""The live system on localhost: real services as subprocesses exchanging data over real Zenoh."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import free_port as _free_port

from shared import keys, messages
from shared.live.models import announcement
from shared.pipeline import PipelineConfig, fit_model
from shared.service import Service, load_config, query_health, wait_for_services

NEUROGAZE = str(Path(sys.executable).with_name("neurogaze"))


def test_up_runs_a_whole_session(tmp_path):
    r = subprocess.run(
        # The demo's own calibration (the paper's two recordings of 60 s): fit's acceptance rule refuses
        # about one model in four of two 30 s recordings, and most of shorter ones.
        [NEUROGAZE, "up", "--test-seconds", "10", "--json", "--timeout", "60",
         "--keep-logs", str(tmp_path), "--lake", str(tmp_path / "lake")],
        capture_output=True, text=True, timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    for name in ("acquisition", "preprocessing", "decoder", "controller", "simulator"):
        assert out["services"][name]["pid"] > 0 and "error" not in out["services"][name], out["services"]
    version = out["session"]["model"]["version"]
    assert out["services"]["decoder"]["model_version"] == version
    assert out["services"]["preprocessing"]["model_version"] == version
    for stream in ("eeg/raw", "tracker/raw", "features", "decoder/position"):
        s = out["streams"][stream]
        assert s["lost"] == 0 and s["received"] > 0, (stream, s)
    assert out["streams"]["robot/command"]["received"] > 1000
    assert all(code == 0 for code in out["exit_codes"].values()), out["exit_codes"]
    test = out["session"]["test"]
    assert test["samples"] == 10 * 500
    # The decoder works on the live chain: well above chance, below perfection.
    assert all(0.3 < test["cc"][ax] < 0.999 for ax in "xyz"), test
    assert all(0.1 < test["rmse_cm"][ax] < 20.0 for ax in "xyz"), test
    assert out["latency_ms"]["p50"] > 0  # measured, not judged here: benchmarks/bench_live.py does that
    # Each service's own share of the chain: receipt to its handler's return, which includes the put.
    hops = out["latency_ms"]["hops"]
    assert list(hops) == ["eeg/raw", "features", "decoder/position", "robot/command"]
    for hop in hops.values():
        assert 0 < hop["handler_p50_ms"] <= hop["handler_p99_ms"] and 0 < hop["hop_p50_ms"] <= hop["acq_p50_ms"], hop
    assert hops["robot/command"]["acq_p50_ms"] == out["latency_ms"]["p50"]
    # Real-time scheduling where this user may have it (--realtime-priority 10 by default): each of the
    # five services says in its log that it runs under SCHED_FIFO exactly when up found it allowed.
    fifo = out["scheduling"]["policy"] == "SCHED_FIFO"
    assert out["scheduling"]["priority"] == (10 if fifo else 0), out["scheduling"]
    for name in ("acquisition", "preprocessing", "decoder", "controller", "simulator"):
        log = (tmp_path / f"{name}.log").read_text()
        assert ('"event": "real-time scheduling"' in log) == fifo, (name, out["scheduling"])
    assert '"event": "real-time scheduling"' not in (tmp_path / "recorder.log").read_text()
    assert "x " in r.stdout and "RMSE" in r.stdout  # the readable table precedes the JSON
    # The recorder wrote the session to the lake and the catalog owner indexed it, metrics included.
    rec = out["recording"]
    assert rec["indexed"] and rec["lost"] == 0 and rec["messages"] > 50_000
    assert (tmp_path / "lake" / rec["path"]).is_file()
    assert rec["evaluations"]["x"]["cc"] == pytest.approx(test["cc"]["x"])
    # The RMSE per minute: a 10 s test phase is one window, the whole phase's RMSE.
    [window] = out["metrics"]["window_rmse_cm"]
    assert window["samples"] == 10 * 500 and window["rmse_cm"] == pytest.approx(test["rmse_cm"], rel=1e-9)
    # The session's report beside its MCAP file, named at the end of the run; made from the file
    # alone, it scores the same samples against the same reference as the live session did.
    mcap = tmp_path / "lake" / rec["path"]
    report = tmp_path / "lake" / rec["report"]
    assert report.is_file() and report.parent == mcap.with_name(mcap.stem + ".report")
    assert f"report: {report}" in r.stdout
    page = report.read_text()
    assert f"<h1>Session {out['session']['session_id']}</h1>" in page and (report.parent / "positions.png").is_file()
    for ax in "xyz":
        assert f"<tr><td>{ax}</td><td>{test['cc'][ax]:.3f}</td><td>{test['rmse_cm'][ax]:.2f}</td></tr>" in page
    # The catalog has the window too (the catalog owner has exited: the file opens here).
    q = subprocess.run([NEUROGAZE, "lake", "sql", "--lake", str(tmp_path / "lake"), "--via", "local", "--format", "json",
                        "SELECT axis, window_index, samples, rmse_m FROM window_evaluations ORDER BY axis"],
                       capture_output=True, text=True, timeout=60)
    assert q.returncode == 0, q.stderr
    assert [(w["axis"], w["window_index"], w["samples"]) for w in json.loads(q.stdout)] == [
        ("x", 0, 5000), ("y", 0, 5000), ("z", 0, 5000)]


def test_up_emg_baseline_runs_the_chain_on_the_emg_stream(tmp_path):
    # The EMG linear-envelope baseline of Table I, live: preprocessing moves its subscription from the
    # EEG stream to the EMG stream when the EMG model is announced, and the chain decodes it.
    r = subprocess.run(
        [NEUROGAZE, "up", "--inputs", "emg", "--calibration-seconds", "30", "--test-seconds", "10", "--json",
         "--timeout", "60", "--keep-logs", str(tmp_path), "--lake", str(tmp_path / "lake"),
         "--realtime-priority", "0", "--force"],  # the hot-swap path, not the EMG model's accuracy
        capture_output=True, text=True, timeout=240,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert "eeg/raw" not in out["streams"] and list(out["latency_ms"]["hops"])[0] == "emg/raw", out["streams"]
    for stream in ("emg/raw", "features", "decoder/position"):
        s = out["streams"][stream]
        assert s["lost"] == 0 and s["received"] > 0, (stream, s)
    test = out["session"]["test"]
    assert test["samples"] == 10 * 500 and test["missing"] == 0, test
    # Decoded from the EMG, not noise: clearly informative on some axis (the synthetic subject's
    # arm EMG carries y weakly; Table I's EMG row is the weakest too), and bounded everywhere.
    assert max(test["cc"].values()) > 0.3 and max(test["rmse_cm"].values()) < 25.0, test
    events = [json.loads(line) for line in (tmp_path / "preprocessing.log").read_text().splitlines()]
    assert [e["stream"] for e in events if e["event"] == "listening"] == ["eeg", "emg"]


class _Bus:
    """A router and services started for one test; stopped (SIGTERM) at the end."""

    def __init__(self, tmp: Path) -> None:
        self.port = _free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.procs: dict[str, subprocess.Popen] = {}
        self.tmp = tmp
        self.start("router", [sys.executable, "-m", "services.cli", "router", "--listen", self.endpoint])

    def start(self, name: str, cmd: list[str] | None = None, *extra: str) -> subprocess.Popen:
        cmd = cmd or [sys.executable, "-m", f"services.{name}", "--mode", "peer", "--connect", self.endpoint, *extra]
        log = open(self.tmp / f"{name}.log", "a")
        self.procs[name] = subprocess.Popen(cmd, stdout=log, stderr=log)
        return self.procs[name]

    def stop(self) -> dict[str, int]:
        """SIGTERM upstream first (in start order), each after the previous exited; the router last."""
        codes = {}
        for name in [n for n in self.procs if n != "router"] + ["router"]:
            p = self.procs[name]
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            codes[name] = p.wait(timeout=20)
        return codes


def _models():
    """Two different models of the same channels, fitted offline on generated recordings."""
    from tests.recordings import make_recording
    from shared.dsp import interpolate_positions

    recs = []
    for seed in (1, 2, 3):
        X, labels, tt, tracked = make_recording(seed, seconds=12.0, rate=500)
        recs.append((X, interpolate_positions(tt, tracked, X.shape[0])))
    a = fit_model(recs[:2], labels, PipelineConfig(order=2))
    b = fit_model(recs[1:], labels, PipelineConfig(order=3))
    return labels, a, b


def test_decoder_hot_swap_drops_no_sample_and_bad_payloads_are_counted(tmp_path):
    labels, model_a, model_b = _models()
    from tests.recordings import write_recording

    sig, pos = write_recording(tmp_path, "live", 5, seconds=30.0)
    bus = _Bus(tmp_path)
    try:
        bus.start("acquisition", None, "--set", "acquisition.source=replay", "--set", f"acquisition.eeg_file={sig}",
                  "--set", f"acquisition.positions_file={pos}")
        bus.start("preprocessing")
        bus.start("decoder")
        config = load_config(overrides={"zenoh.mode": "peer", "zenoh.connect": [bus.endpoint]})
        with Service("tester", config) as svc:
            got: list[tuple[int, str]] = []
            cond = threading.Condition()

            def on_pos(msg):
                with cond:
                    got.append((msg.header.sample_index, msg.model_version))
                    cond.notify_all()

            svc.subscribe(keys.decoder_position(svc.site), messages.DecodedPosition, on_pos)
            announce = svc.publisher(keys.model_announce(svc.site), messages.ModelAnnouncement)
            svc.ready()
            wait_for_services(svc.session, svc.site, ["acquisition", "preprocessing", "decoder"], timeout=60)
            msg_a, va = announcement(model_a)
            msg_b, vb = announcement(model_b)
            announce.put(msg_a)
            with cond:
                assert cond.wait_for(lambda: len(got) >= 1500, timeout=60)
            announce.put(msg_b)
            with cond:
                assert cond.wait_for(lambda: any(v == vb for _, v in got) and len(got) >= 4000, timeout=60)

            # Foreign and malformed payloads on neurogaze keys: counted, never fatal.
            raw = svc.session.declare_publisher(keys.eeg_raw(svc.site))
            for payload in (b"\x00garbage", b"", messages.encode(messages.JointState())):
                raw.put(payload)
            raw.undeclare()
            svc.session.put(keys.features(svc.site), b"\xff\xff\xff")
            with cond:
                n = len(got)
                assert cond.wait_for(lambda: len(got) >= n + 500, timeout=30)  # still decoding
            health = query_health(svc.session, svc.site, "preprocessing")
            malformed = {s.key: s.malformed for s in health.streams}
            assert malformed[keys.eeg_raw(svc.site)] >= 2
            dec_health = query_health(svc.session, svc.site, "decoder")
            assert {s.key: s.malformed for s in dec_health.streams}[keys.features(svc.site)] >= 1
        idx = np.array([i for i, _ in got])
        versions = [v for _, v in got]
        assert np.all(np.diff(idx) == 1), "decoded positions must be contiguous across the hot-swap"
        switches = [k for k in range(1, len(versions)) if versions[k] != versions[k - 1]]
        assert versions[0] == va and versions[-1] == vb and len(switches) == 1
    finally:
        codes = bus.stop()
    assert all(c == 0 for c in codes.values()), codes


@pytest.mark.parametrize("name", ["acquisition", "preprocessing", "decoder", "controller", "simulator"])
def test_neurogaze_service_command_takes_every_service_flag(name):
    """``neurogaze <service> --connect ...`` is ``python -m services.<service> --connect ...``."""
    r = subprocess.run([NEUROGAZE, name, "--mode", "client", "--connect", "tcp/127.0.0.1:1",
                        "--set", "zenoh.connect_timeout_ms=300"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert f"{name}: error: cannot open a Zenoh client session" in r.stderr and "Traceback" not in r.stderr
