"""The session conductor: runs a session as the paper does (Section III) with the services on the bus.

:func:`run_session` waits for the services and the streams, records the calibration phase (two
recordings of the signal with the tracker), fits the model (:func:`shared.live.session.fit_from_trials`),
announces it on ``model/announce`` (decoders hot-swap), answers ``model/current`` for services
restarted mid-session, runs the test phase (with drift checks, :class:`DriftChecks`, when asked),
scores it against the tracker (Table I's metrics, eqs. 26-27, and the lag) and marks every step with
a ``SessionEvent`` the recorder files with the session.  :func:`session_recording` then asks the
catalog owner where the recorder put the session.

``neurogaze session`` (:mod:`services.session.__main__`) runs it with services already up;
``neurogaze up`` starts them on localhost and runs it in-process.  A problem with the session's
input or with the services it waits for is a :class:`SessionError`: one line, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

__all__ = ["SESSION_SERVICES", "DriftChecks", "SessionError", "drift_check_errors", "recorded", "run_session",
           "session_recording"]

#: Services a session needs before it starts.
SESSION_SERVICES = ("acquisition", "preprocessing", "decoder", "controller", "simulator")


class SessionError(Exception):
    """A session that cannot go on (bad option, a service or stream that never came), worth one line."""


def progress(text: str) -> None:
    print(f"[neurogaze] {text}", file=sys.stderr, flush=True)


#: A drift check's timing on the 500 Hz clock: the target is published this far ahead of the newest
#: sample the session has seen (the bus's latency and acquisition's read-ahead), the eyes move for
#: ``move`` and are settled ``settle`` after they arrive (the anchor samples start then).
DRIFT_CHECK_LEAD_S, DRIFT_CHECK_MOVE_S, DRIFT_CHECK_SETTLE_S = 0.05, 0.8, 0.3
#: The last drift check is planned to end this long before the test phase does: the checks' thread
#: may wake late on a loaded machine, and a check then starts (and ends) that much later.
DRIFT_CHECK_SLACK_S = 0.5


class DriftChecks:
    """The drift checks of a test phase (``--drift-check-every``): a thread publishes each check's
    :class:`Anchor` when the newest sample seen (``latest_index()``) reaches the check's time
    (waiting on the ``clock`` collector's index, the stream that arrives first, not on a timer),
    and :meth:`stop` returns what it published.

    ``plan`` (:func:`shared.anchors.plan_drift_checks`) gives the points and the times, in seconds
    from the test phase's first index; the indices are set when a check is published: the eyes are
    asked to move from the newest index seen plus :data:`DRIFT_CHECK_LEAD_S`, fixate from
    :data:`DRIFT_CHECK_MOVE_S` later, and the anchor samples run from :data:`DRIFT_CHECK_SETTLE_S`
    after that to the end of the dwell.
    """

    def __init__(self, publish: Any, clock: Any, latest_index: Any, plan: list, *, session_id: str,
                 rate: float = 500.0, progress: Any = None) -> None:
        self.publish, self.clock, self.latest_index, self.plan = publish, clock, latest_index, plan
        self.session_id, self.rate, self.progress = session_id, rate, progress
        self.published: list[dict] = []
        self.error: BaseException | None = None
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    def anchor(self, check_id: int, check: Any, move_from: int) -> Any:
        """The :class:`Anchor` of ``check`` (a :class:`shared.anchors.DriftCheck`) with the eyes asked to move at ``move_from``."""
        from shared import messages

        dwell_from = move_from + int(round((check.dwell_from_s - check.move_from_s) * self.rate))
        msg = messages.Anchor(x_m=check.point[0], y_m=check.point[1], z_m=check.point[2], check_id=check_id,
                              source="drift-check", move_from_index=move_from, dwell_from_index=dwell_from,
                              end_index=dwell_from + int(round((check.dwell_to_s - check.dwell_from_s) * self.rate)))
        msg.header.sample_index = dwell_from + int(round((check.anchor_from_s - check.dwell_from_s) * self.rate))
        msg.header.session_id = self.session_id
        msg.header.acq_time_ns = time.time_ns()
        return msg

    def start(self, first_index: int) -> None:
        self._thread = threading.Thread(target=self._run, args=(int(first_index),), name="drift checks", daemon=True)
        self._thread.start()

    def _run(self, first: int) -> None:
        lead = int(round(DRIFT_CHECK_LEAD_S * self.rate))
        try:
            for n, check in enumerate(self.plan, start=1):
                due = first + int(round(check.move_from_s * self.rate)) - lead
                # The anchor's indices count from latest_index(), so the schedule does too (the
                # decoded stream may lag the tracker under load, and the check would slip by as much).
                while self.latest_index() < due:
                    self.clock.wait_for_index(due, 0.5)
                    if self._done.is_set():
                        return
                if self._done.is_set():
                    return
                msg = self.anchor(n, check, self.latest_index() + lead)
                self.publish(msg)
                self.published.append({"check_id": n, "point_m": list(check.point),
                                       "move_from_index": msg.move_from_index, "dwell_from_index": msg.dwell_from_index,
                                       "anchor_from_index": msg.header.sample_index, "end_index": msg.end_index})
                if self.progress:
                    self.progress(f"drift check {n}: look at ({check.point[0]:.3f}, {check.point[1]:.3f}, "
                                  f"{check.point[2]:.3f}) m from sample {msg.move_from_index}")
        except BaseException as exc:  # reported by stop(), not lost in a thread
            self.error = exc

    def stop(self) -> list[dict]:
        """Stop publishing; the checks published, in order."""
        self._done.set()
        if self._thread is not None:
            self._thread.join(5.0)
        if self.error is not None:
            raise self.error
        return self.published


def drift_check_errors(checks: list[dict], decoded: Any, tracker: Any | None) -> None:
    """Add to each published check the mean distance (over its anchor samples) from the point to the
    decoded position (``decoded_error_cm``) and, with ground truth, to the tracker (``tracker_error_mm``)."""
    import numpy as np

    for name, col, scale in (("decoded_error_cm", decoded, 100.0), ("tracker_error_mm", tracker, 1000.0)):
        if col is None:
            continue
        idx, rows = col.rows()
        for c in checks:
            inside = (idx >= c["anchor_from_index"]) & (idx < c["end_index"])
            d = np.linalg.norm(rows[inside] - np.asarray(c["point_m"]), axis=1)
            c[name] = round(float(d.mean()) * scale, 3) if d.size else None


def run_session(svc: Any, opts: argparse.Namespace, *, wait_for: tuple[str, ...] = SESSION_SERVICES) -> dict:
    """Run one session with the services on the bus; returns the session's report (see ``up``)."""
    import numpy as np

    from shared import keys, messages
    from shared.live.models import announcement
    from shared.live.session import IndexedCollector, fit_from_trials, score_test, trial_from
    from shared.model_file import ModelFileError, load_model, save_model
    from shared.pipeline import PipelineConfig
    from shared.service import QueuePolicy, wait_for_services

    site = svc.site
    experiment = opts.experiment
    ground_truth = experiment != "III"
    if not ground_truth and not opts.model:
        raise SessionError("Experiment III has no ground truth to calibrate on: give --model (a model fitted on Experiment I)")
    every, dwell = float(opts.drift_check_every or 0.0), float(opts.drift_check_dwell)
    if not (math.isfinite(dwell) and dwell > 0):
        raise SessionError(f"--drift-check-dwell must be a positive number of seconds, got {opts.drift_check_dwell}")
    if every and not (math.isfinite(every) and every > DRIFT_CHECK_MOVE_S + dwell):
        raise SessionError(f"--drift-check-every {opts.drift_check_every} leaves no time between checks: each takes "
                        f"{DRIFT_CHECK_MOVE_S:g} s to look there and {dwell:g} s of dwell (0 turns them off)")
    rate = 500.0
    signal_kind = opts.inputs
    infos: dict[str, list[str]] = {}
    info_arrived = threading.Condition()
    collectors: dict[str, IndexedCollector] = {}
    first_decoded: dict[str, int] = {}
    decoded_seen = threading.Condition()

    def on_info(msg: Any) -> None:
        with info_arrived:
            if msg.stream not in infos:
                infos[msg.stream] = list(msg.channel_names)
                collectors[msg.stream] = IndexedCollector(len(msg.channel_names))
            info_arrived.notify_all()

    def on_block(stream: str):
        def handler(msg: Any) -> None:
            col = collectors.get(stream)
            if col is None:
                return
            block = messages.block_array(msg)
            for row, values in enumerate(block):
                col.add(msg.header.sample_index + row, values)
        return handler

    decoded = IndexedCollector(3)

    def on_decoded(msg: Any) -> None:
        decoded.add(msg.header.sample_index, np.array([msg.x_m, msg.y_m, msg.z_m]))
        with decoded_seen:
            if msg.model_version not in first_decoded:
                first_decoded[msg.model_version] = msg.header.sample_index
                decoded_seen.notify_all()

    # Services (re)started mid-session fetch the model in use from model/current: the catalog owner
    # answers with the session's announced model; without one, this session does.
    from shared.live.current_model import CurrentModelFallback

    current = CurrentModelFallback(svc.session, site)
    events = svc.publisher(keys.session_events(site), messages.SessionEvent)
    announce = svc.publisher(keys.model_announce(site), messages.ModelAnnouncement)
    for stream in ("eeg", "emg", "tracker"):
        svc.subscribe(keys.stream_info(site, stream), messages.StreamInfo, on_info)
    robot: dict[str, Any] = {}
    robot_arrived = threading.Condition()

    def on_robot(msg: Any) -> None:
        with robot_arrived:
            robot["info"] = msg
            robot_arrived.notify_all()

    robot_sub = svc.subscribe(keys.robot_info(site), messages.RobotInfo, on_robot)
    # Only the streams this session uses, and the raw signal only until the model is fitted: every
    # subscription costs CPU on a 2-core machine.  The handlers are short: inline, no thread hop.
    inline = QueuePolicy.INLINE
    if signal_kind == "eeg":
        signal_sub = svc.subscribe(keys.eeg_raw(site), messages.EegBlock, on_block("eeg"), policy=inline)
    else:
        signal_sub = svc.subscribe(keys.emg_raw(site), messages.EmgBlock, on_block("emg"), policy=inline)
    if ground_truth:
        svc.subscribe(keys.tracker_raw(site), messages.TrackerBlock, on_block("tracker"), policy=inline)
    svc.subscribe(keys.decoder_position(site), messages.DecodedPosition, on_decoded, policy=inline)
    svc.ready()

    progress(f"waiting for services: {', '.join(wait_for)}")
    try:
        wait_for_services(svc.session, site, wait_for, timeout=opts.timeout)
    except TimeoutError as exc:
        raise SessionError(str(exc)) from None
    # The arm the robot announces (four times a second): into the session's metadata and report.  With a
    # simulator among the services there must be one; `up --arm` also checks it is the one asked for.
    expected_arm = getattr(opts, "arm", None)
    with robot_arrived:
        if not robot_arrived.wait_for(lambda: "info" in robot, timeout=opts.timeout if "simulator" in wait_for else 2.0) \
                and "simulator" in wait_for:
            raise SessionError(f"the simulator announced no arm on robot/info within {opts.timeout:g} s")
    robot_sub.close()
    arm = robot["info"].arm if "info" in robot else None
    if expected_arm and arm != expected_arm:
        raise SessionError(f"--arm {expected_arm}: the robot announces arm {arm!r} (a controller and simulator "
                           f"of another arm are running on this bus)")
    needed = [signal_kind] + (["tracker"] if ground_truth else [])
    with info_arrived:
        if not info_arrived.wait_for(lambda: all(s in infos for s in needed), timeout=opts.timeout):
            missing = [s for s in needed if s not in infos]
            raise SessionError(f"no stream description for {', '.join(missing)} from acquisition within {opts.timeout:g} s "
                            f"(does the source have {signal_kind} and a tracker?)")
    # A window starts just past the newest sample seen: wait for one of each stream first, or a
    # window could start before samples published before this session subscribed (never to come).
    for stream in needed:
        if not collectors[stream].wait_for_index(0, opts.timeout):
            raise SessionError(f"no {stream} sample from acquisition within {opts.timeout:g} s")
    session_id = uuid.uuid4().hex[:12]
    report: dict[str, Any] = {"session_id": session_id, "subject": opts.subject, "experiment": experiment,
                              "inputs": signal_kind, "arm": arm}

    def event(kind: int, **fields: Any) -> None:
        msg = messages.SessionEvent(kind=kind, subject=opts.subject, experiment=experiment, **fields)
        msg.header.session_id = session_id
        msg.header.sample_index = max(latest_index(), 0)
        msg.header.acq_time_ns = time.time_ns()
        events.put(msg)

    def latest_index() -> int:
        """The newest acquisition index any collected stream has delivered (-1 before any)."""
        return max([c.latest_index for c in (*collectors.values(), decoded)], default=-1)

    def collect(streams: list[IndexedCollector], seconds: float, label: str) -> int:
        # Streams run a few samples apart (resampler vs. tracker interpolation): start 50 ms after the
        # newest index any of them has delivered, so no row of the window can arrive before it is armed.
        start = max(latest_index(), *(c.latest_index for c in streams)) + 25
        n = int(round(seconds * rate))
        for c in streams:
            c.arm(start, start + n)
        deadline = time.monotonic() + seconds + opts.timeout
        step = max(1.0, seconds / 6)
        while True:
            if all(c.wait_until_complete(min(step, max(0.0, deadline - time.monotonic()))) for c in streams):
                break
            if time.monotonic() >= deadline:
                got = min(c.count for c in streams)
                raise SessionError(f"{label}: only {got} of {n} samples arrived within {seconds + opts.timeout:g} s "
                                "and the streams did not move past the window")
            progress(f"{label}: {min(c.count for c in streams) / rate:.1f} / {seconds:g} s")
        return start

    t_start = time.monotonic()
    event(messages.EventKind.SESSION_START, detail_json=json.dumps({"calibration_s": opts.calibration_seconds,
                                                                     "test_s": opts.test_seconds, "arm": arm}))
    try:
        if opts.model:
            try:
                model = load_model(opts.model)
            except ModelFileError as exc:
                raise SessionError(str(exc)) from None
            report["calibration"] = {"model_file": str(opts.model)}
        else:
            event(messages.EventKind.PHASE_START, phase="calibration")
            trials = []
            half = opts.calibration_seconds / 2.0
            for t in (1, 2):
                event(messages.EventKind.TRIAL_START, phase="calibration", trial=t)
                progress(f"calibration recording {t}/2 ({half:g} s)")
                collect([collectors[signal_kind], collectors["tracker"]], half, f"calibration {t}/2")
                event(messages.EventKind.TRIAL_END, phase="calibration", trial=t)
                trials.append(trial_from(collectors[signal_kind], collectors["tracker"]))
            event(messages.EventKind.PHASE_END, phase="calibration")
            progress("fitting the model")
            try:
                model = fit_from_trials(trials, infos[signal_kind], PipelineConfig(inputs=signal_kind),
                                        provenance={"session": session_id, "subject": opts.subject,
                                                    "experiment": experiment}, force=opts.force)
            except ValueError as exc:
                raise SessionError(f"fitting failed: {exc}") from None
            report["calibration"] = {"trials": [{"first_index": t.first_index, "samples": int(t.signals.shape[0]),
                                                 "missing": t.missing} for t in trials],
                                     "fit_seconds": round(model.provenance["fit_seconds"], 3)}
        signal_sub.close()  # the test phase needs decoded and tracker positions only
        if opts.out_model:
            save_model(model, opts.out_model)
        trained_on = str(model.provenance.get("session", session_id)) if opts.model else session_id
        msg, version = announcement(model, subject=opts.subject, session_id=trained_on)
        msg.header.session_id = session_id
        current.set(msg)
        report["model"] = {"version": version, "order": model.system.order, "channels": model.selected_channels,
                           "components": model.pca.n_components, "inputs": model.config.inputs}
        progress(f"model {version}: order {model.system.order}, {len(model.selected_channels)} channels, "
                  f"{model.pca.n_components} components; announcing")
        announce.put(msg)
        with decoded_seen:
            if not decoded_seen.wait_for(lambda: version in first_decoded, timeout=opts.timeout):
                raise SessionError(f"the decoder did not produce positions with model {version} within {opts.timeout:g} s")
        event(messages.EventKind.PHASE_START, phase="test")
        streams = [decoded] + ([collectors["tracker"]] if ground_truth else [])
        progress(f"test phase ({opts.test_seconds:g} s)")
        checker = None
        if every:
            # Points and times from the planner (seed 0: the same targets every session), the last
            # check ending DRIFT_CHECK_SLACK_S before the phase does.
            from shared.anchors import plan_drift_checks

            plan = plan_drift_checks(opts.test_seconds - DRIFT_CHECK_SLACK_S, every, move_s=DRIFT_CHECK_MOVE_S,
                                     dwell_s=dwell, settle_s=DRIFT_CHECK_SETTLE_S)
            if not plan:
                progress(f"no drift check fits in a {opts.test_seconds:g} s test phase every {every:g} s")
            anchors_pub = svc.publisher(keys.anchors(site), messages.Anchor)
            clock = collectors["tracker"] if ground_truth else decoded  # the tracker arrives ahead of the chain
            checker = DriftChecks(anchors_pub.put, clock, latest_index, plan, session_id=session_id, rate=rate,
                                  progress=progress)
            checker.start(latest_index() + 25)  # where collect() starts the window
        try:
            collect(streams, opts.test_seconds, "test")
        finally:
            drift_checks = checker.stop() if checker is not None else []
        drift_check_errors(drift_checks, decoded, collectors["tracker"] if ground_truth else None)
        if ground_truth:
            try:
                report["test"] = score_test(decoded, collectors["tracker"], model.config.position_filter)
            except ValueError as exc:  # e.g. the acquisition restarted past the window: nothing to score
                raise SessionError(f"{exc} (was a service down for all of it?)") from None
            # The recorder files these metrics with the session; the catalog indexes them as an evaluation.
            # window_rmse_cm: eq. (26) per minute, indexed as window_evaluations; the index window lets a
            # report made from the file alone score exactly these samples.
            detail = {"metrics": {k: report["test"][k] for k in ("cc", "rmse_cm", "lag_ms", "reference")},
                      "model_version": version,
                      **{k: report["test"][k] for k in ("samples", "missing", "first_index", "end_index",
                                                        "window_rmse_cm")}}
        else:
            idx, D = decoded.rows()
            report["test"] = {"samples": int(idx.size), "decoded_range_m": (D.max(axis=0) - D.min(axis=0)).tolist(),
                              "note": "Experiment III has no ground truth"}
            detail = {"model_version": version, "samples": report["test"]["samples"]}
        report["test"]["drift_checks"] = drift_checks
        event(messages.EventKind.PHASE_END, phase="test", detail_json=json.dumps(detail))
    finally:
        event(messages.EventKind.SESSION_END)
        current.close()
    report["duration_s"] = round(time.monotonic() - t_start, 2)
    return report


def session_recording(svc: Any, config: Any, session_id: str, timeout: float) -> tuple[dict | None, Any]:
    """The session's recording and report, when a recorder and a catalog owner are up (else None);
    and the lake as this host sees it, if it holds that recording."""
    from shared.service import live_services
    from storage.lake import LakeError, lake_from_section
    from storage.owner import OWNER_SERVICE

    if not {"recorder", OWNER_SERVICE} <= set(live_services(svc.session, svc.site, timeout=2.0)):
        return None, None
    try:
        lake = lake_from_section(config.section("lake"))
    except LakeError:
        lake = None
    try:  # the report's existence is checked below, where the file is seen
        rec = recorded(svc, session_id, timeout, query_timeout=5.0)
    except LakeError as exc:  # the owner refused or is out of reach (access control): the session is done anyway
        return {"indexed": False, "note": f"the catalog owner did not say where the session was recorded: {exc}"}, None
    if lake is not None and rec.get("indexed") and not lake.absolute(rec["path"]).is_file():
        lake = None  # the recorder's lake is not mounted here: paths stay relative to its root
    if lake is not None and rec.get("report") and not lake.absolute(rec["report"]).is_file():
        rec["report"] = None
        rec["report_note"] = f"the recorder made no report (see its log); `neurogaze lake report {session_id}` makes it"
    return rec, lake


def recorded(svc: Any, session_id: str, timeout: float, lake: Any = None, *, query_timeout: float = 30.0) -> dict:
    """Where the recorder put the session, as the catalog owner indexed it, and its report.

    Waits until the catalog has the session's recording (the recorder finishes the file 1 s after
    SESSION_END, writes the report beside it, then asks the owner to index it, so an indexed
    session's report is already written or has failed).  Paths are relative to the lake root; with
    ``lake`` (this host sees the lake) the report is checked to exist.
    """
    from storage.owner import CatalogClient
    from storage.session_report import report_html

    client = CatalogClient(svc.session, svc.site, timeout=query_timeout)
    deadline = time.monotonic() + timeout
    while True:
        rows = client.sql("SELECT r.path, r.messages, r.bytes, s.lost FROM recordings r JOIN sessions s USING (session_id) "
                          "WHERE r.session_id = ? ORDER BY r.path", [session_id]).rows
        if rows or time.monotonic() >= deadline or svc.stopping.is_set():
            break
        svc.stopping.wait(0.25)
    if not rows:
        return {"indexed": False, "note": "the catalog has no recording of this session yet; run `neurogaze lake index`"}
    evals = client.sql("SELECT axis, cc, rmse_m FROM evaluations WHERE session_id = ? ORDER BY axis", [session_id]).rows
    path, n_messages, n_bytes, lost = rows[0]
    out = {"indexed": True, "path": path, "messages": n_messages, "bytes": n_bytes, "lost": lost,
           "evaluations": {axis: {"cc": cc, "rmse_cm": None if rmse is None else rmse * 100} for axis, cc, rmse in evals},
           "report": report_html(Path(path)).as_posix()}
    if lake is not None and not lake.absolute(out["report"]).is_file():
        out["report"] = None
        out["report_note"] = (f"the recorder made no report (see its log); `neurogaze lake report {session_id}` makes it")
    return out
