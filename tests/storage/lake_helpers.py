"""Helpers of the lake tests: stamping messages like a publisher, a small fitted model, the Node checker.

:class:`Stamper` gives each key a publisher id and consecutive sequence numbers, exactly what
``shared.service.Publisher.put`` does, so a :class:`storage.recorder.Recorder` fed in-process sees
what it sees on the bus.  :func:`node_check` runs ``tests/storage/node/check_mcap.mjs`` (the official
TypeScript MCAP reader); its npm packages are installed by ``.ci/run`` or, if missing, here, and an
unreachable registry fails the test with the npm output rather than skipping it.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np

from shared import keys, messages

__all__ = ["NODE_DIR", "MONTH_NS", "Stamper", "fitted_model", "node_check", "event", "metrics_detail",
           "model_announcement", "record_evaluated_session", "generate_lake", "TestSession", "record_test_session", "report_lake"]

NODE_DIR = Path(__file__).resolve().parent / "node"


class Stamper:
    """Stamps headers per key (publisher id, sequence numbers, send time) like our publishers."""

    def __init__(self, site: str = "lab1") -> None:
        self.site = site
        self.seq: dict[str, int] = {}
        self.publisher_id: dict[str, int] = {}
        self.sent: dict[str, int] = {}

    def key(self, stream: str) -> str:
        return keys.key(self.site, stream)

    def payload(self, stream: str, msg: Any, *, skip: int = 0, restart: bool = False) -> tuple[str, bytes]:
        """The (key, payload) of ``msg`` on ``stream``; ``skip`` sequence numbers are left out first
        (a gap), ``restart`` starts a new publisher instance."""
        k = self.key(stream)
        if restart or k not in self.publisher_id:
            self.publisher_id[k] = int.from_bytes(os.urandom(8), "little") or 1
            self.seq[k] = 0
        self.seq[k] += skip
        h = msg.header
        h.seq = self.seq[k]
        h.publisher_id = self.publisher_id[k]
        h.send_time_ns = (h.acq_time_ns or time.time_ns()) + 150_000
        self.seq[k] += 1
        self.sent[k] = self.sent.get(k, 0) + 1
        return k, messages.encode(msg)

    def feed(self, recorder: Any, stream: str, msg: Any, **kw: Any) -> None:
        k, payload = self.payload(stream, msg, **kw)
        recorder.on_sample(k, payload, msg.header.send_time_ns + 100_000)


def event(kind: int, session_id: str, t_ns: int, **fields: Any) -> Any:
    """A :class:`SessionEvent` of ``kind`` for ``session_id`` at ``t_ns``."""
    msg = messages.SessionEvent(kind=kind, **fields)
    msg.header.session_id = session_id
    msg.header.acq_time_ns = t_ns
    return msg


def metrics_detail(cc: float, rmse_cm: float, model_version: str, lag_ms: dict | None = None,
                   reference: str | None = None) -> str:
    """A TRIAL_END detail with Table I's metrics, the shape of ``shared.metrics.axis_metrics``
    (``lag_ms`` and ``reference`` as the live session adds them since issue 16; None: left out)."""
    metrics: dict = {"cc": {"x": cc, "y": cc - 0.05, "z": cc - 0.1},
                     "rmse_cm": {"x": rmse_cm, "y": rmse_cm + 0.5, "z": rmse_cm + 1.0}}
    if lag_ms is not None:
        metrics["lag_ms"] = lag_ms
    if reference is not None:
        metrics["reference"] = reference
    return json.dumps({"metrics": metrics, "model_version": model_version})


@functools.lru_cache(maxsize=1)
def fitted_model() -> Any:
    """A real decoder model fitted on two short generated recordings (under a second)."""
    from shared.pipeline import fit_model
    from tests.recordings import make_recording

    recordings = []
    labels: list[str] = []
    for seed in (1, 2):
        X, labels, tt, tracked = make_recording(seed, seconds=12, rate=500)
        t = np.arange(X.shape[0]) / 500.0
        Z = np.column_stack([np.interp(t, tt, tracked[:, i]) for i in range(3)])
        recordings.append((X, Z))
    return fit_model(recordings, labels, provenance={"subject": "B", "session": "train-1"})


@functools.lru_cache(maxsize=1)
def _node_ready() -> str:
    node = shutil.which("node")
    npm = shutil.which("npm")
    if node is None or npm is None:
        raise AssertionError("node and npm are needed to check MCAP files with the official TypeScript reader; "
                             "neither is optional (install Node.js >= 18)")
    if not (NODE_DIR / "node_modules" / "@mcap" / "core").is_dir():
        cmd = [npm, "ci", "--no-audit", "--no-fund"] if (NODE_DIR / "package-lock.json").is_file() else \
              [npm, "install", "--no-audit", "--no-fund"]
        proc = subprocess.run(cmd, cwd=NODE_DIR, capture_output=True, text=True, timeout=300)
        if proc.returncode != 0:
            raise AssertionError(
                f"`{' '.join(cmd)}` in {NODE_DIR} failed (is the npm registry reachable?); the MCAP files "
                f"cannot be checked by the official reader without it:\n{proc.stdout[-2000:]}{proc.stderr[-2000:]}"
            )
    return node


def node_check(path: str | Path, *, expect_ok: bool = True) -> dict[str, Any]:
    """The Node checker's JSON report of ``path`` (asserts it succeeded unless ``expect_ok`` is False)."""
    node = _node_ready()
    proc = subprocess.run([node, str(NODE_DIR / "check_mcap.mjs"), str(path)], capture_output=True,
                          text=True, timeout=120)
    try:
        report = json.loads(proc.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        raise AssertionError(f"the Node checker printed no JSON (exit {proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    if expect_ok:
        assert proc.returncode == 0 and report.get("ok"), f"the official reader refused {path}: {report}"
    return report


MONTH_NS = 2_629_746 * 10**9  # the views' month: 30.436875 days


def model_announcement(version: str, subject: str, trained_ns: int, trained_on: str) -> Any:
    """A small :class:`ModelAnnouncement` whose JSON model says when it was created."""
    from datetime import datetime, timezone

    created = datetime.fromtimestamp(trained_ns / 1e9, tz=timezone.utc).isoformat()
    doc = json.dumps({"format": "neurogaze-model", "version": 1, "created": created,
                      "config": {"order": 3, "block_rows": 20}}).encode()
    msg = messages.ModelAnnouncement(model_version=version, subject=subject, trained_on_session=trained_on,
                                     n_inputs=4, n_outputs=3, order=3, model=doc, media_type="application/json")
    msg.header.acq_time_ns = trained_ns
    return msg


def record_evaluated_session(lake: Any, session_id: str, subject: str, experiment: str, start_ns: int,
                             model: Any, cc: float, rmse_cm: float, *, samples: int = 20,
                             lag_ms: dict | None = None, reference: str | None = None) -> Path:
    """Record, in-process, a short test session evaluated with ``model``; returns the finished file."""
    from storage.recorder import Recorder, RecorderOptions

    rec = Recorder(lake, "lab1", RecorderOptions(fsync=False, min_free_mb=0), session_id=session_id,
                   clock_ns=lambda: start_ns + samples * 2_000_000 + 10**9)
    rec.start()
    st = Stamper()
    E = messages.EventKind
    st.feed(rec, "session/events", event(E.SESSION_START, session_id, start_ns, subject=subject, experiment=experiment))
    st.feed(rec, "model/announce", model)
    st.feed(rec, "session/events", event(E.PHASE_START, session_id, start_ns + 1, phase="test"))
    st.feed(rec, "session/events", event(E.TRIAL_START, session_id, start_ns + 2, phase="test", trial=1))
    for i in range(samples):
        st.feed(rec, "eeg/raw", messages.sample_block(messages.EegBlock, np.full(4, float(i)), sample_index=i,
                                                      acq_time_ns=start_ns + i * 2_000_000))
    end = start_ns + samples * 2_000_000
    st.feed(rec, "session/events", event(E.TRIAL_END, session_id, end, phase="test", trial=1,
                                          detail_json=metrics_detail(cc, rmse_cm, model.model_version, lag_ms,
                                                                     reference)))
    st.feed(rec, "session/events", event(E.PHASE_END, session_id, end + 1, phase="test"))
    st.feed(rec, "session/events", event(E.SESSION_END, session_id, end + 2))
    path = rec.close()
    assert path is not None
    return path


def generate_lake(lake: Any, *, months: int = 12, per_month: int = 2, start_ns: int = 1_735_689_600 * 10**9) -> dict:
    """A lake of evaluated sessions across ``months``: subject B's CC falls 0.02 per month since its
    model was trained, subject C's stays at 0.70 (deterministic wiggle of +-0.01 around both)."""
    expected = {}
    for subject, slope, base in (("B", -0.02, 0.85), ("C", 0.0, 0.70)):
        model = model_announcement(f"model-{subject}", subject, start_ns, f"train-{subject}")
        for month in range(months):
            for k in range(per_month):
                t = start_ns + month * MONTH_NS + (k + 1) * 3 * 86400 * 10**9
                age = (t - start_ns) / MONTH_NS
                wiggle = 0.01 if (month + k) % 2 else -0.01
                record_evaluated_session(lake, f"{subject}-{month:02d}-{k}", subject, "I", t, model,
                                         base + slope * age + wiggle, 3.0 - 10 * slope * age)
        expected[subject] = slope
    return expected


class TestSession:
    """What :func:`record_test_session` recorded: the file, the live score, the drift checks."""

    __test__ = False  # not a pytest class

    def __init__(self, path: Path, session_id: str, first_index: int, score: dict, anchors: list, version: str) -> None:
        self.path = path
        self.session_id = session_id
        self.first_index = first_index
        self.score = score
        self.anchors = anchors
        self.version = version


def record_test_session(lake: Any, session_id: str = "t1", *, start_ns: int = 1_735_689_600 * 10**9,
                        seconds: float = 25.0, window_s: float = 10.0, first_index: int = 7_000,
                        with_detail: bool = True, with_tracker: bool = True, calibration_only: bool = False,
                        subject: str = "B", position_filter: Any = None) -> TestSession:
    """Record, in-process, a session's test phase as ``neurogaze up`` would publish it: the tracker
    (blocks of 10 samples), decoded positions one per sample that drift away from it over time
    (so the RMSE grows from window to window), two drift checks (``Anchor``), and a ``PHASE_END``
    whose detail is what :func:`shared.live.session.score_test` returns for the same samples,
    collected through its real :class:`IndexedCollector` (``window_s`` windows)."""
    from dataclasses import asdict

    from shared.live.session import IndexedCollector, score_test
    from shared.pipeline import FilterSpec, PipelineConfig
    from storage.recorder import Recorder, RecorderOptions

    rate = 500.0
    n = int(round(seconds * rate))
    t = np.arange(n) / rate
    tracked = np.column_stack([0.35 + 0.08 * np.sin(2 * np.pi * 0.2 * t), 0.05 * np.cos(2 * np.pi * 0.13 * t),
                               0.1 + 0.06 * np.sin(2 * np.pi * 0.31 * t + 1.0)])
    drift = np.outer(t / seconds, [0.04, -0.03, 0.02])  # 0 at the start, 2-4 cm at the end
    wiggle = 0.004 * np.column_stack([np.sin(2 * np.pi * 1.1 * t), np.cos(2 * np.pi * 0.7 * t), np.sin(2 * np.pi * 0.9 * t)])
    decoded = tracked + drift + wiggle
    # The model's document carries the configuration as a model file does (``config``: the
    # PipelineConfig); a position filter other than the default shows the report reads it.
    config = PipelineConfig(position_filter=position_filter or FilterSpec(3, 3.0))
    version = f"mv-{session_id}"
    msg = model_announcement(version, subject, start_ns, session_id)
    msg.model = json.dumps({"format": "neurogaze-model", "version": 1, "created": "2025-01-01T00:00:00+00:00",
                            "config": asdict(config)}).encode()
    idx0 = first_index
    ns = lambda i: start_ns + int((i - idx0 + 2_000) * 2_000_000)  # acquisition time of sample index i
    rec = Recorder(lake, "lab1", RecorderOptions(fsync=False, min_free_mb=0), session_id=session_id,
                   clock_ns=lambda: ns(idx0 + n + 500))
    rec.start()
    st = Stamper()
    E = messages.EventKind

    def ev(kind: int, at: int, **fields: Any) -> None:
        m = event(kind, session_id, ns(at), subject=subject, experiment="I", **fields)
        m.header.sample_index = at
        st.feed(rec, "session/events", m)

    ev(E.SESSION_START, idx0 - 2_000, detail_json=json.dumps({"calibration_s": 0, "test_s": seconds}))
    msg.header.acq_time_ns = ns(idx0 - 1_000)
    st.feed(rec, "model/announce", msg)
    if calibration_only:
        ev(E.PHASE_START, idx0 - 900, phase="calibration")
        ev(E.PHASE_END, idx0 - 100, phase="calibration")
        ev(E.SESSION_END, idx0)
        path = rec.close()
        assert path is not None
        return TestSession(path, session_id, idx0, {}, [], version)
    ev(E.PHASE_START, idx0 - 25, phase="test")
    anchors = []
    for check, (a, b) in enumerate(((int(0.2 * n), int(0.2 * n) + 1000), (int(0.7 * n), int(0.7 * n) + 1000)), start=1):
        point = tracked[a + 200]
        anchor = messages.Anchor(x_m=point[0], y_m=point[1], z_m=point[2], end_index=idx0 + b, check_id=check,
                                 source="drift-check", move_from_index=idx0 + a - 300, dwell_from_index=idx0 + a - 100)
        anchor.header.session_id = session_id
        anchor.header.sample_index = idx0 + a
        anchor.header.acq_time_ns = ns(idx0 + a)
        anchors.append((idx0 + a, idx0 + b, tuple(float(v) for v in point)))
        st.feed(rec, "anchors", anchor)
    decoded_c, tracker_c = IndexedCollector(3), IndexedCollector(3)
    decoded_c.arm(idx0, idx0 + n)
    tracker_c.arm(idx0, idx0 + n)
    for k in range(0, n, 10):
        i = idx0 + k
        if with_tracker:
            st.feed(rec, "tracker/raw", messages.sample_block(messages.TrackerBlock, tracked[k:k + 10], sample_index=i,
                                                              acq_time_ns=ns(i), session_id=session_id))
        for j in range(k, min(k + 10, n)):
            d = messages.DecodedPosition(x_m=decoded[j, 0], y_m=decoded[j, 1], z_m=decoded[j, 2], model_version=version)
            d.header.sample_index, d.header.acq_time_ns, d.header.session_id = idx0 + j, ns(idx0 + j), session_id
            st.feed(rec, "decoder/position", d)
            decoded_c.add(idx0 + j, decoded[j])
            tracker_c.add(idx0 + j, tracked[j])
    # Without a tracker there is nothing to score (Experiment III): the event says as much as run_session's.
    score = score_test(decoded_c, tracker_c, config.position_filter, window_s=window_s) if with_tracker else {"samples": n}
    detail: dict[str, Any] = {"model_version": version, "samples": score["samples"]}
    if with_detail and with_tracker:
        detail.update({"metrics": {k: score[k] for k in ("cc", "rmse_cm")}, "missing": score["missing"],
                       **{k: score[k] for k in ("first_index", "end_index", "window_rmse_cm")}})
    ev(E.PHASE_END, idx0 + n + 40, phase="test", detail_json=json.dumps(detail))
    ev(E.SESSION_END, idx0 + n + 41)
    path = rec.close()
    assert path is not None
    return TestSession(path, session_id, idx0, score, anchors, version)


def report_lake(root: Path) -> tuple[Any, dict[str, Any]]:
    """One lake for the session-report tests: t1 (drifting, two drift checks, a non-default position
    filter in its model), t2 (no per-minute detail in its PHASE_END), t3 (no tracker), c1
    (calibration only)."""
    from shared.pipeline import FilterSpec
    from storage.lake import Lake

    lake = Lake(root)
    sessions = {
        "t1": record_test_session(lake, "t1", position_filter=FilterSpec(2, 2.5)),
        "t2": record_test_session(lake, "t2", with_detail=False, seconds=12.0),
        "t3": record_test_session(lake, "t3", with_tracker=False, seconds=6.0),
        "c1": record_test_session(lake, "c1", calibration_only=True),
    }
    return lake, sessions
