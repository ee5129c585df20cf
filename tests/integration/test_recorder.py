"""The recorder and the catalog owner as real processes on real Zenoh: a live session end to end,
SIGKILL and recovery, SIGTERM, an unwritable lake and a full disk.

Every process starts through the real CLI (``python -m services.cli recorder|lake ...``); the test
publishes every stream itself with the project's lossless publishers, at 500 Hz, and waits on events
(log lines, liveliness tokens, health counts, process exits), never on fixed sleeps.
"""

from __future__ import annotations

import json
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from shared import keys, messages
from shared.live.models import announcement
from shared.service import Publisher, ZenohSettings, open_session, query_health, wait_for_services
from storage.mcap_reader import iter_messages, last, read_summary, verify_file
from tests.storage.lake_helpers import fitted_model, metrics_detail, node_check
from tests.helpers import LogProc, cli, free_port
from tests.setting import unavailable

ROOT = Path(__file__).resolve().parents[2]
E = messages.EventKind


@pytest.fixture
def procs():
    started: list[LogProc] = []

    def start(*args: str) -> LogProc:
        proc = LogProc.neurogaze(*args)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        proc.kill()




class Streams:
    """Lossless publishers of every stream of a site, stamping one sample of each per call."""

    SAMPLE_STREAMS = ("eeg/raw", "emg/raw", "tracker/raw", "features", "decoder/position", "robot/target",
                      "robot/command", "robot/joint_state", "robot/ee_state")

    def __init__(self, session: Any, site: str, session_id: str = "", streams: tuple[str, ...] = SAMPLE_STREAMS,
                 eeg_channels: int = 32) -> None:
        self.site = site
        self.session_id = session_id
        self.eeg_channels = eeg_channels
        rows = {row.stream: row for row in keys.STREAMS}
        self.pubs = {s: Publisher(session, keys.key(site, s), rows[s].message)
                     for s in (*streams, "eeg/info", "emg/info", "tracker/info", "session/events", "model/announce")}
        self.streams = streams
        self.rng = np.random.default_rng(3)

    def wait_for_recorder(self, timeout: float = 20.0) -> None:
        for pub in self.pubs.values():
            assert pub.wait_for_subscribers(timeout), f"no subscriber on {pub.key}"

    def infos(self) -> None:
        for kind, names in ((messages.EegBlock, [f"E{i}" for i in range(self.eeg_channels)]),
                            (messages.EmgBlock, [f"M{i}" for i in range(5)]), (messages.TrackerBlock, ["x", "y", "z"])):
            info = messages.stream_info(kind, names, sample_rate_hz=500.0, source="test")
            info.header.acq_time_ns = time.time_ns()
            self.pubs[f"{info.stream}/info"].put(info)

    def event(self, kind: int, **fields: Any) -> None:
        msg = messages.SessionEvent(kind=kind, **fields)
        msg.header.session_id = self.session_id
        msg.header.acq_time_ns = time.time_ns()
        self.pubs["session/events"].put(msg)

    def sample(self, i: int) -> None:
        t = time.time_ns()
        sid = self.session_id
        v = float(np.sin(i / 50.0))
        make = {
            "eeg/raw": lambda: messages.sample_block(messages.EegBlock, self.rng.standard_normal(self.eeg_channels) * 20,
                                                     sample_index=i, acq_time_ns=t, session_id=sid),
            "emg/raw": lambda: messages.sample_block(messages.EmgBlock, np.full(5, v), sample_index=i, acq_time_ns=t),
            "tracker/raw": lambda: messages.sample_block(messages.TrackerBlock, [0.3 + 0.1 * v, 0.0, 0.1], sample_index=i,
                                                         acq_time_ns=t),
            "features": lambda: messages.features_message([v, -v, 0.5, 0.1], [v, 0.0, -v], sample_index=i, acq_time_ns=t),
            "decoder/position": lambda: messages.DecodedPosition(x_m=0.3 + 0.1 * v, y_m=0.01, z_m=0.1, y=[v, 0, -v],
                                                                 model_version="m"),
            "robot/target": lambda: messages.RobotTarget(x_m=0.5, y_m=0.1 * v, z_m=0.6),
            "robot/command": lambda: messages.JointCommand(velocity_rad_s=[0.01 * v] * 7),
            "robot/joint_state": lambda: messages.JointState(position_rad=[v] * 7, velocity_rad_s=[0.0] * 7),
            "robot/ee_state": lambda: messages.EndEffectorState(x_m=0.5, y_m=0.1 * v, z_m=0.6, qw=1.0),
        }
        for stream in self.streams:
            msg = make[stream]()
            h = msg.header
            if not h.acq_time_ns:
                h.sample_index, h.acq_time_ns = i, t
            self.pubs[stream].put(msg)

    def run(self, n: int, rate_hz: float = 500.0, start: int = 0, on_sample: Any = None) -> None:
        t0 = time.perf_counter()
        for k in range(n):
            delay = t0 + k / rate_hz - time.perf_counter()
            if delay > 0:
                time.sleep(delay)  # pacing at 500 Hz, not synchronisation
            self.sample(start + k)
            if on_sample is not None:
                on_sample(start + k)

    def sent(self) -> dict[str, int]:
        return {"/" + s: pub.seq for s, pub in self.pubs.items() if pub.seq}


def health_counts(session: Any, site: str) -> tuple[dict[str, Any], dict[str, float]]:
    h = query_health(session, site, "recorder")
    return {s.key: s for s in h.streams}, {c.name: c.value for c in h.counters}


def test_live_session_recorded_end_to_end_read_by_both_readers_and_indexed(procs, tmp_path):
    port, site, lake = free_port(), "rec1", tmp_path / "lake"
    endpoint = f"tcp/127.0.0.1:{port}"
    owner = procs("lake", "serve", "--lake", str(lake), "--site", site, "--listen", endpoint)
    owner.wait_for("ready")
    recorder = procs("recorder", "--lake", str(lake), "--site", site, "--connect", endpoint, "--session-id", "live1",
                     "--subject", "B", "--experiment", "I", "--chunk-interval", "0.5")
    recorder.wait_for("ready")
    session = open_session(ZenohSettings(mode="peer", connect=(endpoint,)))
    try:
        wait_for_services(session, site, ["recorder", "catalog"], timeout=20)
        streams = Streams(session, site, "live1")
        streams.wait_for_recorder()
        model = fitted_model()
        msg, version = announcement(model, subject="B", session_id="live1")
        streams.infos()
        streams.event(E.SESSION_START, subject="B", experiment="I", detail_json=json.dumps({"test_s": 2}))
        streams.pubs["model/announce"].put(msg)
        streams.event(E.PHASE_START, phase="test")
        streams.event(E.TRIAL_START, phase="test", trial=1)
        anchors = Publisher(session, keys.anchors(site), "Anchor")  # a drift check, as the session publishes it
        anchor = messages.Anchor(x_m=0.35, y_m=0.0, z_m=0.1, end_index=700, check_id=1, source="drift-check")
        anchor.header.session_id, anchor.header.sample_index, anchor.header.acq_time_ns = "live1", 500, time.time_ns()
        assert anchors.wait_for_subscribers(20)
        anchors.put(anchor)
        mid: dict[str, Any] = {}

        def midway(i: int) -> None:
            if i == 500:  # drop counts are visible while recording, not only when the file closes
                mid["streams"], mid["counters"] = health_counts(session, site)

        streams.run(1000, on_sample=midway)
        streams.event(E.TRIAL_END, phase="test", trial=1, detail_json=metrics_detail(0.81, 2.5, version))
        streams.event(E.PHASE_END, phase="test")
        streams.event(E.SESSION_END)
        assert recorder.finish(timeout=30) == 0  # its session ended: the recorder ends too
        sent = {**streams.sent(), "/anchors": 1}
    finally:
        session.close()
    eeg_mid = mid["streams"][keys.eeg_raw(site)]
    assert eeg_mid.messages > 0 and eeg_mid.lost == 0 and mid["counters"]["recording"] == 1
    finished = recorder.wait_for("file finished")
    path = Path(finished["path"])
    assert path.relative_to(lake).parts[0] == "B" and path.name == "live1.mcap"
    # Nothing lost: every message of every stream is in the file, and both readers agree.
    report = verify_file(path)
    assert report.per_topic == sent
    node = node_check(path)
    assert node["per_topic"] == sent and node["messages"] == report.messages and node["attachments"] == 1
    assert set(node["fields"]["/eeg/raw"]) >= {"header", "n_channels", "data_uv"}
    summary = read_summary(path)
    names = {r.name for r in summary.metadata}
    assert names >= {"session", "software", "configuration", "phase", "trial", "model", "evaluation", "stream", "recording"}
    assert all(s["lost"] == "0" for s in summary.records("stream"))
    assert last(summary.records("software"))["neurogaze"] and summary.attachments[0].name == f"model-{version}.json"
    eeg = list(iter_messages(path, ["/eeg/raw"]))
    assert [m.sequence for m in eeg] == list(range(1000))
    assert all(m.log_time_ns == m.message.header.acq_time_ns and m.publish_time_ns == m.message.header.send_time_ns
               for m in eeg[:50])
    # After the file, off the recording path, its report beside it: the test phase's decoded against
    # the tracker, the drift check marked (the report is made before the file is indexed).
    written = recorder.wait_for("report written", timeout=5)
    assert written["report"] == "B/" + path.parent.name + "/live1.report/report.html"
    page = (path.parent / "live1.report" / "report.html").read_text()
    assert "<h1>Session live1</h1>" in page and "1000 of 1000 samples have a decoded and a tracked position" in page
    assert "<tr><td>1</td><td>1.0</td><td>1.4</td><td>35.00</td><td>0.00</td><td>10.00</td>" in page
    assert (path.parent / "live1.report" / "positions.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The recorder asked the owner to index the file; `lake sql` reaches the owner, as the owner
    # holds the catalog file (DuckDB's lock keeps this process out).
    recorder.wait_for("indexed by the catalog owner", timeout=5)
    q = cli("lake", "sql", "--lake", str(lake), "--site", site, "--connect", endpoint, "--format", "json",
            "SELECT session_id, subject, experiment, messages, lost FROM sessions")
    assert q.returncode == 0, q.stderr
    assert json.loads(q.stdout) == [{"session_id": "live1", "subject": "B", "experiment": "I",
                                     "messages": report.messages, "lost": 0}]
    q = cli("lake", "sql", "--lake", str(lake), "--site", site, "--connect", endpoint, "--format", "json",
            "SELECT axis, round(cc, 2) AS cc FROM evaluations ORDER BY axis")
    assert json.loads(q.stdout) == [{"axis": "x", "cc": 0.81}, {"axis": "y", "cc": 0.76}, {"axis": "z", "cc": 0.71}]
    bad = cli("lake", "sql", "--lake", str(lake), "--site", site, "--connect", endpoint, "DROP TABLE sessions")
    assert bad.returncode == 2 and "read-only" in bad.stderr and "Traceback" not in bad.stderr
    peek = cli("lake", "sql", "--lake", str(lake), "--site", site, "--connect", endpoint,
               "SELECT * FROM read_text('/etc/hostname')")  # the owner reads no files for others
    assert peek.returncode == 2 and "disabled by config" in peek.stderr
    owner.popen.send_signal(signal.SIGTERM)
    assert owner.finish(timeout=15) == 0
    # With the owner gone the catalog opens here; a rebuild from the files alone gives the same session.
    rebuilt = cli("lake", "index", "--lake", str(lake), "--rebuild", "--json")
    assert rebuilt.returncode == 0 and json.loads(rebuilt.stdout)["indexed"] == 1
    q = cli("lake", "ls", "--lake", str(lake), "--format", "json")
    assert [r["session_id"] for r in json.loads(q.stdout)] == ["live1"]


def test_sigkill_mid_session_leaves_a_file_recovered_up_to_its_last_chunk(procs, tmp_path):
    port, site, lake = free_port(), "rec2", tmp_path / "lake"
    recorder = procs("recorder", "--lake", str(lake), "--site", site, "--listen", f"tcp/127.0.0.1:{port}",
                     "--session-id", "killed", "--subject", "C", "--chunk-interval", "0.3",
                     "--set", "recorder.index=false")
    opened = recorder.wait_for("file opened")
    session = open_session(ZenohSettings(mode="peer", connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        wait_for_services(session, site, ["recorder"], timeout=20)
        streams = Streams(session, site, "killed", streams=("eeg/raw", "decoder/position"))
        streams.wait_for_recorder()
        streams.event(E.SESSION_START, subject="C", experiment="II")
        streams.run(750)
        counts, counters = health_counts(session, site)
        received = counts[keys.eeg_raw(site)].messages
        assert counters["bytes_written"] > 0 and received > 0
        recorder.popen.kill()  # SIGKILL: no chance to finish the file
        recorder.popen.wait(10)
    finally:
        session.close()
    part = Path(opened["path"])
    assert part.name == "killed.mcap.part" and part.exists()
    out = cli("lake", "recover", "--lake", str(lake), "--json")
    assert out.returncode == 0, out.stderr
    [report] = json.loads(out.stdout)
    kept = report["per_topic"]["/eeg/raw"]
    # Lost at most the open chunk: 0.3 s of chunk plus the 0.1 s chunk clock, with slack for a loaded machine.
    assert received - 500 * 1.5 <= kept <= received and report["chunks"] >= 2 and report["lost"] == 0
    eeg = [m.message.header.sample_index for m in iter_messages(report["output"], ["/eeg/raw"])]
    assert eeg == list(range(kept))
    node_check(report["output"])
    summary = read_summary(report["output"])
    assert last(summary.records("recording"))["recovered"] == "true"
    assert last(summary.records("session"))["subject"] == "C"


def test_sigterm_writes_everything_received_and_finishes_the_file(procs, tmp_path):
    port, site, lake = free_port(), "rec3", tmp_path / "lake"
    recorder = procs("recorder", "--lake", str(lake), "--site", site, "--listen", f"tcp/127.0.0.1:{port}",
                     "--set", "recorder.index=false")
    recorder.wait_for("ready")
    session = open_session(ZenohSettings(mode="peer", connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        wait_for_services(session, site, ["recorder"], timeout=20)
        streams = Streams(session, site, "t1", streams=("eeg/raw",))
        streams.wait_for_recorder()
        streams.event(E.SESSION_START, subject="D", experiment="I*")
        streams.run(400, rate_hz=2000.0)
        deadline = time.monotonic() + 20
        while health_counts(session, site)[0][keys.eeg_raw(site)].messages < 400:  # bounded poll of a count
            assert time.monotonic() < deadline, "the recorder did not receive 400 messages"
            threading.Event().wait(0.05)
    finally:
        session.close()
    recorder.popen.send_signal(signal.SIGTERM)
    t0 = time.monotonic()
    assert recorder.finish(timeout=20) == 0 and time.monotonic() - t0 < 10
    path = Path(recorder.wait_for("file finished")["path"])
    assert path.suffix == ".mcap" and path.relative_to(lake).parts[0] == "D"
    assert verify_file(path).per_topic == {"/eeg/raw": 400, "/session/events": 1}
    assert last(read_summary(path).records("recording"))["end_reason"] == "recorder stopped"
    # Stopping, the recorder starts no report (whoever stopped it waits for it to exit, not to plot).
    assert "lake report" in recorder.wait_for("no report: the recorder is stopping; `neurogaze lake report` makes it")["event"]
    assert not path.with_name("t1.report").exists()


def test_an_unwritable_lake_is_a_clear_error_at_start(procs, tmp_path):
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("")
    recorder = procs("recorder", "--lake", str(blocker / "lake"), "--session-id", "x",
                     "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert recorder.finish(timeout=30) == 3
    err = [line for line in recorder.stderr if line.startswith("recorder: error:")]
    assert len(err) == 1 and "cannot create the lake root" in err[0] and "Not a directory" in err[0]
    assert "Traceback" not in "".join(recorder.stderr)


@pytest.fixture
def small_disk(tmp_path):
    mount = tmp_path / "small"
    mount.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=320k", "tmpfs", str(mount)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        unavailable(f"the kernel refuses a tmpfs mount here ({proc.stderr.strip() or proc.returncode}): "
                    "the full-disk path is covered by tests/storage with /dev/full")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def test_a_full_disk_stops_the_session_with_a_clear_error_and_a_recoverable_file(procs, small_disk, tmp_path):
    port, site = free_port(), "rec4"
    recorder = procs("recorder", "--lake", str(small_disk), "--site", site, "--listen", f"tcp/127.0.0.1:{port}",
                     "--session-id", "full", "--subject", "B", "--chunk-interval", "0.2",
                     "--set", "recorder.min_free_mb=0", "--set", "recorder.index=false")
    opened = recorder.wait_for("file opened")
    session = open_session(ZenohSettings(mode="peer", connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        wait_for_services(session, site, ["recorder"], timeout=20)
        # 256 channels of noise (zstd cannot shrink it): about 1 MB/s, so 320 kB fill within a second.
        streams = Streams(session, site, "full", streams=("eeg/raw",), eeg_channels=256)
        streams.wait_for_recorder()
        k = 0
        while recorder.popen.poll() is None and k < 5000:
            streams.run(100, start=k)
            k += 100
    finally:
        session.close()
    assert recorder.finish(timeout=30) == 3
    err = [line for line in recorder.stderr if line.startswith("recorder: error:")]
    assert len(err) == 1 and "No space left on device (ENOSPC)" in err[0] and "lake recover" in err[0]
    stopped = recorder.wait_for("recording stopped")
    assert stopped["path"] == opened["path"]
    out = tmp_path / "rescued.mcap"
    rescued = cli("lake", "recover", opened["path"], "--out", str(out), "--json")
    assert rescued.returncode == 0, rescued.stderr
    [report] = json.loads(rescued.stdout)
    assert report["messages"] > 0
    eeg = [m.message.header.sample_index for m in iter_messages(out, ["/eeg/raw"])]
    assert eeg == list(range(len(eeg)))
