"""Faults on the locked-down three-host layout, in network namespaces (tests/faults/lab.py).

One lab serves the module: three routers over TLS with access control, the five services on their
hosts, and two witnesses (robot host: the arm's commands and state; compute host: EEG, decoded
positions) that print what arrives, window by window.  Each test injects faults during a session and
asserts only what must hold whatever the machine's load: the robot stops while its targets are cut
off and tracks again after, the session completes (or ends with one clear error line), nothing the
recorder received goes unaccounted, every service comes back.  What was lost and how long recovery
took is printed per fault (``pytest -s`` shows it) and summed up in deploy/SECURITY.md.

Fault lengths are held with :func:`hold`: a cable out for three seconds *is* the fault, not a wait
standing in for an event; every consequence is awaited on the witnesses' lines or the processes' logs.

The lab's acquisition runs at half speed (:data:`LAB_SPEED`; every other service at its own rate, the
simulator's 500 Hz included).  Three hosts' processes on one machine carry about 17,000 messages a
second at real time, the recorder's subscription to every stream nearly half of them, and that needs
more than the two cores of the machines these tests run on: measured there, the lab used 190-195 %
CPU, the EEG reached the compute host up to 12 s late while a session and a recorder ran, and the
controller, dropping every position older than 0.25 s, sent only stops (so a test waiting for the arm
to track failed on load, not on a fault).  At half speed the same lab kept the EEG under 40 ms late
and the commands' targets under 70 ms old.  Session lengths below are stream seconds (samples / 500):
each takes twice as long on the wall clock.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import pytest

from tests.faults.lab import ROOT, Lab, Proc, lab_or_skip
from tests.setting import unavailable

EXTRA_ROLES = {"robot": "witness-robot", "compute": "witness-compute+slow-reader"}
GRANTS = ["witness-robot=robot/command+robot/joint_state", "witness-compute=eeg/raw", "slow-reader=eeg/raw"]
LAB_SPEED = 0.5  # the acquisition's speed in the lab (see the module docstring)
SERVICES = ("acquisition", "preprocessing", "decoder", "controller", "simulator")
AT_REST = 0.01  # rad/s: the arm is still
CAUGHT_UP_MS = 50.0  # a message this young on arrival: the backlog has drained


def hold(seconds: float) -> None:
    """Keep a fault in place for ``seconds``: the fault's own length, not a wait for an event."""
    time.sleep(seconds)


def report(line: str) -> None:
    print(f"FAULT {line}", flush=True)


def ready(proc: Proc, timeout: float = 120.0) -> float:
    line = proc.wait_for_line(lambda l: '"event": "ready"' in l, timeout)
    assert line is not None, f"{proc.label} never became ready:\n{proc.tail()}"
    return float(json.loads(line)["ts"])


def _witness(line: str) -> dict[str, Any] | None:
    if not line.startswith('{"witness"'):
        return None
    try:
        return json.loads(line)
    except ValueError:
        return None


def windows(proc: Proc, stream: str, start: float = 0.0, stop: float = float("inf")) -> list[tuple[float, dict]]:
    """The witness's windows of ``stream`` ending in ``(start, stop]``."""
    out = []
    for line in list(proc.lines):
        rec = _witness(line)
        if rec is not None and start < rec["witness"] <= stop:
            out.append((rec["witness"], rec[stream]))
    return out


def await_window(proc: Proc, stream: str, pred: Any, after: float, timeout: float = 60.0) -> float | None:
    """End time of the first window after ``after`` whose counts satisfy ``pred``; None on timeout."""
    def check(line: str) -> bool:
        rec = _witness(line)
        return rec is not None and rec["witness"] > after and pred(rec[stream])

    line = proc.wait_for_line(check, timeout)
    return None if line is None else float(json.loads(line)["witness"])


def tracking(w: dict) -> bool:
    return w["n"] > 0 and w["stop"] == 0


def start_session(lab: Lab, *args: str) -> Proc:
    return lab.run_in("compute", "session", ["-m", "services.cli", "session", "--config", lab.role_config("compute"),
                                             "--zenoh-config", lab.zenoh_config("compute", "session"), "--json", *args])


def session_result(proc: Proc, timeout: float = 240.0) -> tuple[int, dict | None]:
    code = proc.popen.wait(timeout)
    proc._reader.join(10)
    found = [l for l in proc.lines if l.startswith('{"session_id"')]
    return code, (json.loads(found[-1]) if found else None)


def start_recorder(lab: Lab, lake: Path, *extra: str) -> Proc:
    return lab.start("recorder", "--lake", str(lake), "--set", "recorder.index=false", *extra)


def accounting(path: Path) -> dict[str, dict[str, int]]:
    """Per stream of a session file: what its messages show and, when the file was finished (not
    recovered), what its stream record says.

    ``gaps`` counts the sequence numbers missing between each publisher's first and last message in
    the file; a finished file's ``lost`` must equal it (every gap the recorder saw, and only those, is
    written down).  ``first`` and ``last`` are the lowest and highest sample index in the file.
    """
    from storage.mcap_reader import iter_messages, read_summary

    records = {r["topic"]: r for r in read_summary(path).records("stream")}
    seqs: dict[str, dict[int, set[int]]] = defaultdict(lambda: defaultdict(set))
    counts: dict[str, int] = defaultdict(int)
    lo: dict[str, int] = {}
    hi: dict[str, int] = {}
    for m in iter_messages(path):
        h = m.message.header
        seqs[m.topic][h.publisher_id].add(h.seq)
        counts[m.topic] += 1
        lo[m.topic] = min(lo.get(m.topic, h.sample_index), h.sample_index)
        hi[m.topic] = max(hi.get(m.topic, h.sample_index), h.sample_index)
    out = {}
    for topic in counts:
        entry = {"messages": counts[topic], "gaps": sum(max(s) - min(s) + 1 - len(s) for s in seqs[topic].values()),
                 "publishers": len(seqs[topic]), "first": lo[topic], "last": hi[topic]}
        rec = records.get(topic)
        if rec is not None:
            entry.update(record_messages=int(rec["messages"]), lost=int(rec["lost"]), restarts=int(rec["restarts"]),
                         skipped_samples=int(rec["skipped_samples"]))
        out[topic.lstrip("/")] = entry
    return out


SAMPLE_STREAMS = ("eeg/raw", "emg/raw", "tracker/raw", "features", "decoder/position", "robot/target",
                  "robot/command", "robot/joint_state", "robot/ee_state")


def check_accounting(acc: dict[str, dict[str, int]]) -> None:
    """Every message of the file is in its stream record, and every gap the file shows is counted."""
    for stream in SAMPLE_STREAMS:
        if stream not in acc or "lost" not in acc[stream]:
            continue  # absent, or a recovered file (its records went with the crash)
        a = acc[stream]
        assert a["messages"] == a["record_messages"], (stream, a)
        assert a["lost"] == a["gaps"], (stream, a)


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faultlab")
    lab = lab_or_skip(tmp, extra_roles=EXTRA_ROLES, grants=GRANTS, speed=LAB_SPEED)
    try:
        for host in ("amplifier", "compute", "robot"):
            lab.start_router(host)
        for name in SERVICES:
            lab.start(name)
        lab.start_witness("robot", "witness-robot", ["robot/command", "robot/joint_state"])
        lab.start_witness("compute", "witness-compute", ["eeg/raw"])  # what the tests read there: each stream costs CPU
        # A model fitted offline while the services start: later sessions skip their calibration.
        model = _offline_model(tmp)
        for label in [*SERVICES, "witness-robot", "witness-compute"]:
            ready(lab.procs[label])
        lab.model = model
        yield lab
        codes = lab.stop_all()
        # Whatever was killed and restarted, what runs at the end stops cleanly on SIGTERM.
        assert all(c == 0 for c in codes.values()), codes
    finally:
        left = lab.remove()
        assert not left, f"left behind: {left}"


def _offline_model(tmp: Path) -> Path:
    out = tmp / "model.json"
    trains = []
    for seed in (11, 12):
        folder = tmp / f"train{seed}"
        subprocess.run([sys.executable, "-m", "services.cli", "simulate-subject", "--subject", "B", "--experiment", "I",
                        "--seconds", "20", "--seed", str(seed), "--out", str(folder)],
                       cwd=ROOT, check=True, capture_output=True, timeout=120)
        trains += ["--train", str(folder / "eeg.bdf"), str(folder / "positions.csv")]
    subprocess.run([sys.executable, "-m", "services.cli", "fit", *trains, "--out", str(out)],
                   cwd=ROOT, check=True, capture_output=True, timeout=120)
    return out


def test_cables_pulled_and_put_back(lab, tmp_path):
    """Amplifier-compute cut in calibration, compute-robot cut in the test phase, 3 s each."""
    wc, wr = lab.procs["witness-compute"], lab.procs["witness-robot"]
    lake = tmp_path / "lake"
    rec = start_recorder(lab, lake)
    ready(rec)
    # --force: a 10 s calibration fails fit's acceptance rule; this test is about faults, not accuracy
    sess = start_session(lab, "--calibration-seconds", "10", "--test-seconds", "8", "--timeout", "40", "--force")
    assert sess.wait_for_line(lambda l: "calibration recording 1/2" in l, 90), sess.tail()

    # --- the amplifier's cable, mid-calibration ---
    cut = time.time()
    lab.cut("amplifier")
    hold(3.0)
    lab.restore("amplifier")
    restored = time.time()
    back = await_window(wc, "eeg/raw", lambda w: w["n"] > 0, restored, 30)
    caught_up = await_window(wc, "eeg/raw", lambda w: w["n"] > 0 and w["max_lat_ms"] < CAUGHT_UP_MS, restored, 60)
    assert back is not None and caught_up is not None, wc.tail()
    during = windows(wc, "eeg/raw", cut + 0.5, restored)
    assert during and all(w["n"] == 0 for _, w in during), "no EEG crosses a pulled cable"
    backlog_ms = max(w["max_lat_ms"] for _, w in windows(wc, "eeg/raw", restored, caught_up))

    # --- the robot's cable, mid-test ---
    assert sess.wait_for_line(lambda l: "test phase" in l, 120), sess.tail()
    assert await_window(wr, "robot/command", tracking, time.time(), 30) is not None, wr.tail()
    cut2 = time.time()
    lab.cut("robot")
    hold(3.0)
    lab.restore("robot")
    restored2 = time.time()
    again = await_window(wr, "robot/command", tracking, restored2, 60)
    assert again is not None, "tracking resumes once the cable is back"
    commands = windows(wr, "robot/command", cut2, restored2)
    states = windows(wr, "robot/joint_state", cut2, restored2)
    # The controller's watchdog: once the last targets in flight are spent, every command is a stop.
    late = [w for t, w in commands if t > cut2 + 1.5 and w["n"]]
    assert late and all(w["stop"] == w["n"] for w in late), commands
    stopped_at = next((t for t, w in commands if w["n"] and w["stop"] == w["n"]), None)
    rest_at = next((t for t, w in states if w["n"] and w["max_qdot"] < AT_REST), None)
    assert rest_at is not None, f"the arm came to rest while cut off: {states}"
    moving_late = [w["max_qdot"] for t, w in states if t > rest_at and w["n"] and w["max_qdot"] > 5 * AT_REST]
    assert not moving_late, f"the arm moved again while cut off: {moving_late}"
    stalled = sum(0.05 for t, w in states if t > rest_at and w["n"] == 0)
    stale_ms = max((w["max_lat_ms"] for _, w in windows(wr, "robot/command", restored2, again + 1.0) if w["n"]), default=0.0)

    # Positions queued during the cut arrive in a burst once it is back: the controller drops those
    # older than [controller] max_position_age_s (0.25 s) instead of steering by them (they were up
    # to 3.2 s old before it did); the rest is the hop to the witness on a loaded machine.
    assert stale_ms < 500.0, f"commands after the cut built on positions {stale_ms:.0f} ms old"

    code, result = session_result(sess)
    assert code == 0 and result is not None, sess.tail()
    calib = result["calibration"]["trials"]
    assert all(t["missing"] == 0 for t in calib), calib  # delayed by the cut, not lost
    assert result["test"]["missing"] == 0, result["test"]  # the robot's cable carries no session input
    assert rec.stop() == 0
    files = sorted(lake.rglob("*.mcap"))
    assert len(files) == 1, files
    acc = accounting(files[0])
    check_accounting(acc)
    for stream in ("eeg/raw", "emg/raw", "tracker/raw"):
        assert acc[stream]["lost"] == 0 and acc[stream]["skipped_samples"] == 0, (stream, acc[stream])

    report(f"cable amplifier-compute out 3.0 s (calibration): EEG gap at compute {restored - cut:.2f} s, first "
           f"sample {back - restored:.2f} s after the cable, backlog (oldest {backlog_ms:.0f} ms) drained "
           f"{caught_up - restored:.2f} s after; lost: session 0, recorder {acc['eeg/raw']['lost']} of "
           f"{acc['eeg/raw']['messages']} EEG messages")
    report(f"cable compute-robot out 3.0 s (test): commands all stops {stopped_at - cut2 if stopped_at else float('nan'):.2f} s "
           f"after the cut, arm at rest after {rest_at - cut2:.2f} s; joint states stalled on the robot host for "
           f"{stalled:.2f} s of the cut; tracking again {again - restored2:.2f} s after the cable, first commands "
           f"after it built on targets up to {stale_ms:.0f} ms old; lost: session 0, recorder "
           f"{sum(acc[s]['lost'] for s in SAMPLE_STREAMS if s in acc)} messages in all")


def test_each_service_killed_and_restarted_mid_session(lab, tmp_path):
    wc, wr = lab.procs["witness-compute"], lab.procs["witness-robot"]
    lake = tmp_path / "lake"
    rec = start_recorder(lab, lake)
    ready(rec)
    # Stream seconds (56 s on the wall clock at LAB_SPEED): the five restarts took 22-25 s here, and
    # the last (the recorder, which opens a file only for a session in progress) must come inside it.
    test_s = 28
    sess = start_session(lab, "--model", str(lab.model), "--test-seconds", str(test_s), "--timeout", "60")
    assert sess.wait_for_line(lambda l: "test phase" in l, 120), sess.tail()
    assert await_window(wr, "robot/command", tracking, time.time(), 30) is not None, wr.tail()
    results = {}
    for name in ("decoder", "preprocessing", "controller", "simulator", "recorder"):
        killed = time.time()
        lab.kill(name)
        # What the others do without it, awaited before it comes back.
        if name in ("decoder", "preprocessing"):
            seen = await_window(wr, "robot/command", lambda w: w["n"] > 0 and w["stop"] == w["n"], killed, 30)
            assert seen is not None, f"no watchdog stop without the {name}"
        elif name == "controller":
            seen = await_window(wr, "robot/joint_state", lambda w: w["n"] > 0 and w["max_qdot"] < AT_REST, killed, 30)
            assert seen is not None, "the simulator holds the arm when commands stop"
        elif name == "simulator":
            seen = await_window(wr, "robot/joint_state", lambda w: w["n"] == 0, killed, 30)
            assert seen is not None
        proc = start_recorder(lab, lake) if name == "recorder" else lab.start(name)
        started = time.time()
        up = ready(proc)
        if name == "recorder":
            line = proc.wait_for_line(lambda l: '"file opened"' in l, 60)
            assert line is not None, proc.tail()
            resumed = float(json.loads(line)["ts"])
        elif name == "simulator":
            resumed = await_window(wr, "robot/joint_state", lambda w: w["n"] > 0, started, 60)
        else:
            resumed = await_window(wr, "robot/command", tracking, started, 60)
        assert resumed is not None, (f"the chain did not resume after restarting the {name}\n--- {name}:\n{proc.tail()}"
                                     f"\n--- session:\n{sess.tail()}\n--- decoder:\n{lab.procs['decoder'].tail()}")
        results[name] = (started - killed, up - started, resumed - killed)
    code, result = session_result(sess)
    assert code == 0 and result is not None, sess.tail()
    test = result["test"]
    assert test["samples"] + test["missing"] == test_s * 500 and test["missing"] < test_s * 500, test
    # The killed recorder's file is recovered up to its last chunk; the restarted one's is complete.
    assert lab.procs["recorder"].stop() == 0
    r = subprocess.run([sys.executable, "-m", "services.cli", "lake", "recover", "--lake", str(lake), "--json"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    files = sorted(lake.rglob("*.mcap"))
    assert len(files) == 2, files
    accs = [accounting(f) for f in files]
    for acc in accs:
        check_accounting(acc)
    first, second = sorted(accs, key=lambda a: a["eeg/raw"]["first"])
    gap = second["eeg/raw"]["first"] - first["eeg/raw"]["last"] - 1
    assert gap > 0  # the samples of the recorder's own outage are missing from both files
    for name, (down, start, recovered) in results.items():
        report(f"{name} SIGKILL, restarted {down:.2f} s later: ready {start:.2f} s after its start, chain "
               f"recovered {recovered:.2f} s after the kill")
    report(f"session of {test_s} s through those restarts: {test['missing']} of {test_s * 500} test samples missing "
           f"(decoder and preprocessing outages), completed with exit 0")
    report(f"recorder SIGKILL: {gap} EEG samples ({gap / 500:.2f} s) in neither file (its outage plus its "
           f"unwritten chunk); EEG gaps inside the files: {[a['eeg/raw']['gaps'] for a in accs]}")

    # --- the acquisition, last: the source of every index ---
    sess = start_session(lab, "--model", str(lab.model), "--test-seconds", "4", "--timeout", "3")
    assert sess.wait_for_line(lambda l: "test phase" in l, 120), sess.tail()
    killed = time.time()
    lab.kill("acquisition")
    assert await_window(wr, "robot/command", lambda w: w["n"] > 0 and w["stop"] == w["n"], killed, 30) is not None
    proc = lab.start("acquisition")
    started = time.time()
    up = ready(proc)
    resumed = await_window(wc, "eeg/raw", lambda w: w["n"] > 0, started, 60)
    assert resumed is not None
    code, result = session_result(sess)
    # Either the session completes, or it ends with one clear line (no traceback).
    assert code in (0, 2), sess.tail()
    assert "Traceback" not in sess.tail(20000)
    tracking_again = await_window(wr, "robot/command", tracking, started, 60)
    report(f"acquisition SIGKILL, restarted {started - killed:.2f} s later: ready {up - started:.2f} s after its "
           f"start, EEG again {resumed - killed:.2f} s after the kill, robot tracking again "
           f"{(tracking_again - killed) if tracking_again else float('nan'):.2f} s after; session "
           + ("completed" if code == 0 else f"ended cleanly with exit 2: {sess.tail(400).strip().splitlines()[-1]}"))


def test_slow_consumer_and_full_disk(lab, tmp_path):
    wc, wr = lab.procs["witness-compute"], lab.procs["witness-robot"]
    try:
        disk = lab.small_disk("disk", 2)
    except PermissionError as exc:
        unavailable(f"the kernel refused a tmpfs for the full-disk fault: {exc}")
    full = start_recorder(lab, disk, "--set", "recorder.min_free_mb=0")
    ready(full)
    sess = start_session(lab, "--model", str(lab.model), "--test-seconds", "14", "--timeout", "60")
    assert sess.wait_for_line(lambda l: "test phase" in l, 120), sess.tail()
    test_began = time.time()

    # --- a disk that fills under the recorder ---
    code = full.popen.wait(120)
    filled = time.time()
    assert code == 3, full.tail()  # EXIT_LAKE, with one line saying why
    errors = [l for l in full.lines if l.startswith("recorder: error:")]
    assert len(errors) == 1 and "No space left on device" in errors[0], full.tail()
    # Reported, not asserted (services/recorder is not ours): the receive thread's traceback on the way out.
    thread_traceback = any(l.startswith("Traceback") for l in full.lines)
    assert await_window(wr, "robot/command", tracking, filled, 30) is not None, "the chain goes on without it"
    recovered = tmp_path / "recovered.mcap"
    parts = sorted(disk.rglob("*.mcap.part"))
    assert len(parts) == 1, sorted(disk.rglob("*"))
    r = subprocess.run([sys.executable, "-m", "services.cli", "lake", "recover", str(parts[0]), "--out", str(recovered),
                        "--json"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    acc = accounting(recovered)
    check_accounting(acc)
    kept = acc["eeg/raw"]["messages"]

    # --- a reader that cannot keep up with raw EEG (10 ms per message, 500 messages/s) ---
    base = [w["max_lat_ms"] for _, w in windows(wc, "eeg/raw", time.time() - 2.0) if w["n"]]
    slow = lab.start_witness("compute", "slow-reader", ["eeg/raw"], slow_us=10000)
    began = ready(slow)
    hold(4.0)
    left = time.time()
    assert slow.stop() == 0
    slow_report = [json.loads(l)["final"] for l in slow.lines if l.startswith('{"final"')]
    assert slow_report, slow.tail()
    counts = next(iter(slow_report[0].values()))
    assert counts["lost"] == 0, counts  # slow, not lossy: what it took, it took in order and whole
    during = windows(wc, "eeg/raw", began, left)
    worst_ms = max((w["max_lat_ms"] for _, w in during if w["n"]), default=0.0)
    caught_up = await_window(wc, "eeg/raw", lambda w: w["n"] > 0 and w["max_lat_ms"] < CAUGHT_UP_MS, left, 60)
    assert caught_up is not None, "the chain catches up once the slow reader is gone"
    robot_worst = max((w["max_lat_ms"] for _, w in windows(wr, "robot/command", began, left) if w["n"]), default=0.0)

    code, result = session_result(sess)
    assert code == 0 and result is not None, sess.tail()
    report(f"full disk (2 MB tmpfs) under a recorder: full {filled - test_began:.1f} s into the test phase, it "
           f"stopped with exit 3 and one error line; {kept} EEG messages recovered from its file, "
           f"the chain and the session went on (test missing {result['test']['missing']})"
           + ("; its receive thread printed a traceback on the way out (ZError from try_recv on the closed "
              "channel, services/recorder/__main__.py drain)" if thread_traceback else ""))
    report(f"slow EEG reader (10 ms/message) for 4 s: it took {counts['messages']} messages, lost 0; worst EEG age "
           f"at compute {max(base, default=0):.1f} ms in the 2 s before it, {worst_ms:.0f} ms while it read, robot "
           f"commands' {robot_worst:.0f} ms; caught up {caught_up - left:.2f} s after it left")


def test_a_role_certificate_is_no_use_from_another_host(lab):
    """The robot's controller certificate, copied to the compute host and used over the LAN, opens a
    TLS session with the robot's router but is granted nothing: roles are honoured on loopback only."""
    controller = lab.zenoh_config("robot", "controller")
    args = ["-m", "tests.faults.witness", "--name", "controller", "--keys", "robot/joint_state", "--window-ms", "100",
            "--zenoh-config", controller]
    # The positive control: the same certificate on the robot host itself reads joint states.
    control = lab.run_in("robot", "control", [*args, "--config", lab.role_config("robot")])
    stolen = lab.run_in("compute", "stolen", [*args, "--config", lab.role_config("compute"),
                                              "--connect", "tls/10.200.0.3:7447"])
    try:
        ready(stolen)  # the TLS session opened: the certificate is the lab's
        ready(control)

        def total(proc: Proc) -> int:
            return sum(w["n"] for _, w in windows(proc, "robot/joint_state"))

        got = control.wait_for_line(lambda _l: total(control) >= 1000, 60)
        assert got is not None, control.tail()
        assert total(stolen) == 0, "a role's certificate worked from another host"
    finally:
        assert control.stop() == 0
        assert stolen.stop() == 0
    report(f"stolen role certificate: the controller's, used from the compute host, opened a TLS session and "
           f"read nothing while the same certificate on the robot host read {total(control)} joint states")
