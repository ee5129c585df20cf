"""Live commands: one per service, ``neurogaze session`` and ``neurogaze up``.

* ``neurogaze acquisition|preprocessing|decoder|controller|simulator [flags]`` run one service (the
  same as ``python -m services.<name>``), each on any host (``--connect tcp/HOST:PORT``).
* ``neurogaze session --subject B --experiment I`` runs a session with services that are already up:
  calibration (two recordings with the tracker), fit, model announcement, test phase, Table I's
  metrics for the trial.
* ``neurogaze up`` starts a router and every service on localhost with the synthetic subject, runs a
  session, prints what happened (``--json``: one JSON object at the end), and stops them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

from services.cli import UserError
from services.cli.robot import ARM_CHOICES

__all__ = ["register", "run_session", "SESSION_SERVICES"]

SERVICES = ("acquisition", "preprocessing", "decoder", "controller", "simulator")
#: Services a session needs before it starts.
SESSION_SERVICES = ("acquisition", "preprocessing", "decoder", "controller", "simulator")


def register(sub: argparse._SubParsersAction) -> None:
    for name in SERVICES:  # listed for --help; services.cli.main hands their arguments straight to the service
        p = sub.add_parser(name, help=f"run the {name} service (python -m services.{name}); all its flags apply",
                           add_help=False)
        p.set_defaults(func=_service_command(name))

    from shared.service.config import add_config_arguments

    p = sub.add_parser("session", help="run a session (calibration, fit, test) with services already running")
    _session_arguments(p)
    add_config_arguments(p)
    p.set_defaults(func=_cmd_session)

    p = sub.add_parser("up", help="start every service on localhost with the synthetic subject and run a session")
    _session_arguments(p)
    p.add_argument("--month", type=float, default=0.0, help="months since the subject's first session (synthetic subject)")
    p.add_argument("--seed", type=int, default=1, help="seed of the synthetic subject's recording")
    p.add_argument("--speed", type=float, default=1.0, help="acquisition pacing: 1 = real time")
    p.add_argument("--keep-logs", metavar="DIR", help="write each service's log to DIR/<service>.log")
    p.add_argument("--view", action="store_true", help="also start the live view: Foxglove on ws://127.0.0.1:8765 (display only)")
    p.add_argument("--arm", choices=ARM_CHOICES, help="the arm the controller steers and the simulator (and live "
                   "view) shows (default: [robot] arm of the configuration, pa10; see `neurogaze robot arms`)")
    p.add_argument("--lake", metavar="DIR", help="lake root the recorder writes the session's MCAP file to "
                   "(default: $NEUROGAZE_LAKE, else ~/.local/share/neurogaze/lake)")
    p.add_argument("--no-record", action="store_true", help="do not start the recorder and the catalog owner")
    p.add_argument("--realtime-priority", type=int, default=10, metavar="N",
                   help="run the five real-time services under SCHED_FIFO at N (1-99) where this user may "
                        "(root, CAP_SYS_NICE or ulimit -r); 0: the ordinary scheduler (default 10)")
    p.set_defaults(func=_cmd_up)


def _session_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--subject", default="B", help="subject code (default B)")
    p.add_argument("--experiment", default="I", choices=("I", "I*", "II", "III"), help="experiment of the paper")
    p.add_argument("--inputs", default="eeg", choices=("eeg", "emg"), help="decode EEG (default) or the EMG baseline")
    p.add_argument("--calibration-seconds", type=float, default=120.0,
                   help="length of the calibration phase, split in two recordings (default 120: the paper's "
                        "two recordings of 60 s; fit's acceptance rule refuses one in four models of two 30 s)")
    p.add_argument("--test-seconds", type=float, default=30.0, help="length of the test phase (default 30)")
    p.add_argument("--model", help="use this model file instead of calibrating (needed for Experiment III)")
    p.add_argument("--out-model", help="save the fitted model here")
    p.add_argument("--force", action="store_true",
                   help="decode with the fitted model even if fit's acceptance rule refuses it (held-out score, drift gain)")
    p.add_argument("--json", action="store_true", help="end with one JSON object")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for services and for each phase's data beyond its length")
    p.add_argument("--drift-check-every", type=float, default=0.0, metavar="S",
                   help="during the test phase, a drift check every S seconds: the session publishes a target "
                        "on anchors (the synthetic subject fixates it) and the decoder fuses it (default 0: off)")
    p.add_argument("--drift-check-dwell", type=float, default=1.0, metavar="S",
                   help="seconds the person fixates each drift-check target (default 1.0)")


def _service_command(name: str):
    def run(_args: argparse.Namespace) -> int:
        import importlib

        return int(importlib.import_module(f"services.{name}.__main__").main([]))
    return run


# --------------------------------------------------------------------------------------- session

def _progress(text: str) -> None:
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
    from shared.service import QueuePolicy, message_encoding, wait_for_services

    site = svc.site
    experiment = opts.experiment
    ground_truth = experiment != "III"
    if not ground_truth and not opts.model:
        raise UserError("Experiment III has no ground truth to calibrate on: give --model (a model fitted on Experiment I)")
    every, dwell = float(opts.drift_check_every or 0.0), float(opts.drift_check_dwell)
    if not (math.isfinite(dwell) and dwell > 0):
        raise UserError(f"--drift-check-dwell must be a positive number of seconds, got {opts.drift_check_dwell}")
    if every and not (math.isfinite(every) and every > DRIFT_CHECK_MOVE_S + dwell):
        raise UserError(f"--drift-check-every {opts.drift_check_every} leaves no time between checks: each takes "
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

    current: dict[str, Any] = {"msg": None}

    def on_current(query: Any) -> None:
        msg = current["msg"]
        if msg is not None:
            query.reply(keys.model_current(site), messages.encode(msg), encoding=message_encoding(messages.ModelAnnouncement))

    # Services (re)started mid-session fetch the model in use here.
    model_queryable = svc.session.declare_queryable(keys.model_current(site), on_current)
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

    _progress(f"waiting for services: {', '.join(wait_for)}")
    try:
        wait_for_services(svc.session, site, wait_for, timeout=opts.timeout)
    except TimeoutError as exc:
        raise UserError(str(exc)) from None
    # The arm the robot announces (four times a second): into the session's metadata and report.  With a
    # simulator among the services there must be one; `up --arm` also checks it is the one asked for.
    expected_arm = getattr(opts, "arm", None)
    with robot_arrived:
        if not robot_arrived.wait_for(lambda: "info" in robot, timeout=opts.timeout if "simulator" in wait_for else 2.0) \
                and "simulator" in wait_for:
            raise UserError(f"the simulator announced no arm on robot/info within {opts.timeout:g} s")
    robot_sub.close()
    arm = robot["info"].arm if "info" in robot else None
    if expected_arm and arm != expected_arm:
        raise UserError(f"--arm {expected_arm}: the robot announces arm {arm!r} (a controller and simulator "
                        f"of another arm are running on this bus)")
    needed = [signal_kind] + (["tracker"] if ground_truth else [])
    with info_arrived:
        if not info_arrived.wait_for(lambda: all(s in infos for s in needed), timeout=opts.timeout):
            missing = [s for s in needed if s not in infos]
            raise UserError(f"no stream description for {', '.join(missing)} from acquisition within {opts.timeout:g} s "
                            f"(does the source have {signal_kind} and a tracker?)")
    # A window starts just past the newest sample seen: wait for one of each stream first, or a
    # window could start before samples published before this session subscribed (never to come).
    for stream in needed:
        if not collectors[stream].wait_for_index(0, opts.timeout):
            raise UserError(f"no {stream} sample from acquisition within {opts.timeout:g} s")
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
                raise UserError(f"{label}: only {got} of {n} samples arrived within {seconds + opts.timeout:g} s "
                                "and the streams did not move past the window")
            _progress(f"{label}: {min(c.count for c in streams) / rate:.1f} / {seconds:g} s")
        return start

    t_start = time.monotonic()
    event(messages.EventKind.SESSION_START, detail_json=json.dumps({"calibration_s": opts.calibration_seconds,
                                                                     "test_s": opts.test_seconds, "arm": arm}))
    try:
        if opts.model:
            try:
                model = load_model(opts.model)
            except ModelFileError as exc:
                raise UserError(str(exc)) from None
            report["calibration"] = {"model_file": str(opts.model)}
        else:
            event(messages.EventKind.PHASE_START, phase="calibration")
            trials = []
            half = opts.calibration_seconds / 2.0
            for t in (1, 2):
                event(messages.EventKind.TRIAL_START, phase="calibration", trial=t)
                _progress(f"calibration recording {t}/2 ({half:g} s)")
                collect([collectors[signal_kind], collectors["tracker"]], half, f"calibration {t}/2")
                event(messages.EventKind.TRIAL_END, phase="calibration", trial=t)
                trials.append(trial_from(collectors[signal_kind], collectors["tracker"]))
            event(messages.EventKind.PHASE_END, phase="calibration")
            _progress("fitting the model")
            try:
                model = fit_from_trials(trials, infos[signal_kind], PipelineConfig(inputs=signal_kind),
                                        provenance={"session": session_id, "subject": opts.subject,
                                                    "experiment": experiment}, force=opts.force)
            except ValueError as exc:
                raise UserError(f"fitting failed: {exc}") from None
            report["calibration"] = {"trials": [{"first_index": t.first_index, "samples": int(t.signals.shape[0]),
                                                 "missing": t.missing} for t in trials],
                                     "fit_seconds": round(model.provenance["fit_seconds"], 3)}
        signal_sub.close()  # the test phase needs decoded and tracker positions only
        if opts.out_model:
            save_model(model, opts.out_model)
        trained_on = str(model.provenance.get("session", session_id)) if opts.model else session_id
        msg, version = announcement(model, subject=opts.subject, session_id=trained_on)
        msg.header.session_id = session_id
        current["msg"] = msg
        report["model"] = {"version": version, "order": model.system.order, "channels": model.selected_channels,
                           "components": model.pca.n_components, "inputs": model.config.inputs}
        _progress(f"model {version}: order {model.system.order}, {len(model.selected_channels)} channels, "
                  f"{model.pca.n_components} components; announcing")
        announce.put(msg)
        with decoded_seen:
            if not decoded_seen.wait_for(lambda: version in first_decoded, timeout=opts.timeout):
                raise UserError(f"the decoder did not produce positions with model {version} within {opts.timeout:g} s")
        event(messages.EventKind.PHASE_START, phase="test")
        streams = [decoded] + ([collectors["tracker"]] if ground_truth else [])
        _progress(f"test phase ({opts.test_seconds:g} s)")
        checker = None
        if every:
            # Points and times from the planner (seed 0: the same targets every session), the last
            # check ending DRIFT_CHECK_SLACK_S before the phase does.
            from shared.anchors import plan_drift_checks

            plan = plan_drift_checks(opts.test_seconds - DRIFT_CHECK_SLACK_S, every, move_s=DRIFT_CHECK_MOVE_S,
                                     dwell_s=dwell, settle_s=DRIFT_CHECK_SETTLE_S)
            if not plan:
                _progress(f"no drift check fits in a {opts.test_seconds:g} s test phase every {every:g} s")
            anchors_pub = svc.publisher(keys.anchors(site), messages.Anchor)
            clock = collectors["tracker"] if ground_truth else decoded  # the tracker arrives ahead of the chain
            checker = DriftChecks(anchors_pub.put, clock, latest_index, plan, session_id=session_id, rate=rate,
                                  progress=_progress)
            checker.start(latest_index() + 25)  # where collect() starts the window
        try:
            collect(streams, opts.test_seconds, "test")
        finally:
            drift_checks = checker.stop() if checker is not None else []
        drift_check_errors(drift_checks, decoded, collectors["tracker"] if ground_truth else None)
        if ground_truth:
            report["test"] = score_test(decoded, collectors["tracker"], model.config.position_filter)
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
        model_queryable.undeclare()
    report["duration_s"] = round(time.monotonic() - t_start, 2)
    return report


def _print_table(report: dict) -> None:
    test = report.get("test", {})
    print(f"session {report['session_id']}: subject {report['subject']}, experiment {report['experiment']}, "
          f"{report['inputs'].upper()} inputs" + (f", arm {report['arm']}" if report.get("arm") else ""))
    m = report.get("model", {})
    if m:
        print(f"model {m['version']}: order {m['order']}, channels {', '.join(m['channels'])}")
    if "cc" in test:
        print(f"{'axis':<6}{'CC':>8}{'RMSE (cm)':>12}")
        for ax in ("x", "y", "z"):
            print(f"{ax:<6}{test['cc'][ax]:>8.3f}{test['rmse_cm'][ax]:>12.2f}")
        windows = test.get("window_rmse_cm", [])
        if len(windows) > 1:  # one window is the line above again
            print("RMSE (cm) per minute:  " + "  ".join(
                f"{w['start_s']:.0f}-{w['end_s']:.0f} s: " + "/".join(f"{w['rmse_cm'][ax]:.1f}" for ax in ("x", "y", "z"))
                for w in windows))
    elif test:
        print(f"test phase: {test['samples']} samples decoded ({test.get('note', '')})")


def _cmd_session(args: argparse.Namespace) -> int:
    from shared.service import Service
    from shared.service.bus import BusError
    from shared.service.config import ConfigError, config_from_args

    try:
        config = config_from_args(args)
        with Service("session", config) as svc:
            report = run_session(svc, args)
            recording, lake = _session_recording(svc, config, report["session_id"], args.timeout)
    except (ConfigError, BusError) as exc:
        raise UserError(str(exc)) from None
    _print_table(report)
    _print_recording(recording, lake)
    if recording is not None:
        report["recording"] = recording
    if args.json:
        print(json.dumps(report))
    return 0


def _session_recording(svc: Any, config: Any, session_id: str, timeout: float) -> tuple[dict | None, Any]:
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
        rec = _recorded(svc, session_id, timeout, query_timeout=5.0)
    except LakeError as exc:  # the owner refused or is out of reach (access control): the session is done anyway
        return {"indexed": False, "note": f"the catalog owner did not say where the session was recorded: {exc}"}, None
    if lake is not None and rec.get("indexed") and not lake.absolute(rec["path"]).is_file():
        lake = None  # the recorder's lake is not mounted here: paths stay relative to its root
    if lake is not None and rec.get("report") and not lake.absolute(rec["report"]).is_file():
        rec["report"] = None
        rec["report_note"] = f"the recorder made no report (see its log); `neurogaze lake report {session_id}` makes it"
    return rec, lake


# --------------------------------------------------------------------------------------- up

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _health_summary(svc: Any, names: list[str]) -> dict:
    from shared.service import query_health

    out = {}
    for name in names:
        try:
            h = query_health(svc.session, svc.site, name, timeout=5.0)
        except Exception as exc:  # a service that died is reported, not fatal to the report
            out[name] = {"error": str(exc)}
            continue
        out[name] = {
            "pid": h.pid, "host": h.host, "model_version": h.model_version,
            "streams": {s.key.split("/", 2)[-1] + (" (in)" if s.direction == 2 else " (out)"): {
                "messages": s.messages, "lost": s.lost, "superseded": s.superseded, "malformed": s.malformed,
                "latency_p50_ms": round(s.latency_p50_ms, 3), "latency_p99_ms": round(s.latency_p99_ms, 3),
                "acq_latency_p50_ms": round(s.acq_latency_p50_ms, 3), "acq_latency_p99_ms": round(s.acq_latency_p99_ms, 3),
                "handler_p50_ms": round(s.handler_p50_ms, 3), "handler_p99_ms": round(s.handler_p99_ms, 3),
            } for s in h.streams},
            "counters": {c.name: c.value for c in h.counters},
        }
    return out


def _cmd_up(args: argparse.Namespace) -> int:
    from shared.service import Service, load_config
    from shared.service.bus import BusError

    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    python = sys.executable
    common = ["--mode", "peer", "--connect", endpoint]
    acq = ["--set", f"acquisition.subject={args.subject}", "--set", f"acquisition.experiment={args.experiment}",
           "--set", f"acquisition.seed={args.seed}", "--set", f"acquisition.month={args.month}",
           "--set", f"acquisition.speed={args.speed}"]
    commands = {"router": [python, "-m", "services.cli", "router", "--listen", endpoint]}
    scheduling = _realtime_scheduling(args.realtime_priority)
    _progress(f"scheduling of the real-time services: {scheduling['note']}")
    rt = ["--set", f"service.realtime_priority={scheduling['priority']}"]
    arm = ["--arm", args.arm] if args.arm else []  # else each reads [robot] arm of the configuration
    for name in SERVICES:
        commands[name] = [python, "-m", f"services.{name}", *common, *rt, *(acq if name == "acquisition" else []),
                          *(arm if name in ("controller", "simulator") else [])]
    if args.view:  # off by default: display only, never on the real-time path
        commands["liveview"] = [python, "-m", "services.liveview", *common, *arm]
        _progress("live view: connect Foxglove to ws://127.0.0.1:8765")
    recording = not args.no_record
    lake = None
    if recording:
        from storage.lake import LakeError, lake_from_section

        try:  # the recorder's lake: the same flag and environment resolve it (to print the report's path)
            lake = lake_from_section(load_config().section("lake"), args.lake)
        except LakeError as exc:
            raise UserError(str(exc)) from None
        lake_flag = ["--lake", args.lake] if args.lake else []
        commands["recorder"] = [python, "-m", "services.recorder", *common, *lake_flag]
        commands["catalog"] = [python, "-m", "services.cli", "lake", "serve", *common, *lake_flag]
    services = [n for n in commands if n != "router"]
    logs_dir = Path(args.keep_logs) if args.keep_logs else None
    if logs_dir:
        logs_dir.mkdir(parents=True, exist_ok=True)
    procs: dict[str, subprocess.Popen] = {}
    log_files = []
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")

    def stop_all() -> dict[str, int | None]:
        # Upstream first, each after the one before has exited: a service whose consumers vanished
        # first could sit in a blocking put (reliable + block) until its peer's link times out.
        codes: dict[str, int | None] = {}
        for name in [n for n in commands if n != "router"] + ["router"]:
            p = procs.get(name)
            if p is None:
                continue
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                codes[name] = p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = p.wait()
        for f in log_files:
            f.close()
        return codes

    report: dict[str, Any] = {"router": endpoint, "scheduling": scheduling}
    try:
        for name, cmd in commands.items():
            out = subprocess.DEVNULL
            if logs_dir:
                out = open(logs_dir / f"{name}.log", "w")
                log_files.append(out)
            procs[name] = subprocess.Popen(cmd, stdout=out, stderr=out, env=env)
        _progress(f"started router on {endpoint} and {len(services)} services: "
                  + ", ".join(f"{n} (pid {procs[n].pid})" for n in services))
        config = load_config(overrides={"zenoh.mode": "peer", "zenoh.connect": [endpoint]})
        with Service("session", config) as svc:
            watcher_stop = threading.Event()
            died: list[str] = []

            def watch() -> None:
                while not watcher_stop.wait(0.5):
                    for name, p in procs.items():
                        if p.poll() is not None and name not in died:
                            died.append(name)
                            _progress(f"service {name} exited with code {p.returncode}")

            threading.Thread(target=watch, daemon=True).start()
            try:
                report["session"] = run_session(svc, args, wait_for=tuple(services))
                if recording:
                    report["recording"] = _recorded(svc, report["session"]["session_id"], args.timeout, lake)
            finally:
                report["services"] = _health_summary(svc, services)
                watcher_stop.set()
        report["exit_codes"] = stop_all()
    except BusError as exc:
        stop_all()
        raise UserError(str(exc)) from None
    except BaseException:
        stop_all()
        raise
    summary = _up_summary(report)
    _print_table(report["session"])
    print(f"latency, EEG sample leaving acquisition -> joint command at the simulator: "
          f"p50 {summary['latency_ms']['p50']:.2f} ms, p99 {summary['latency_ms']['p99']:.2f} ms")
    for stream, s in summary["streams"].items():
        tail = f"lost {s['lost']}" + (f"  superseded {s['superseded']} (newest only)" if "superseded" in s else "")
        print(f"  {stream:<22} sent {s['sent']:>7}  received {s['received']:>7}  {tail}")
    _print_recording(summary.get("recording"), lake)
    if args.json:
        print(json.dumps({**summary, "session": report["session"]}))
    return 0


def _realtime_scheduling(priority: int) -> dict:
    """The scheduler ``up`` gives the five real-time services: ``SCHED_FIFO`` at ``priority`` if this
    user may have it (:func:`shared.realtime.fifo_refusal`), else the ordinary one."""
    from shared.realtime import fifo_refusal

    if not 0 <= priority <= 99:
        raise UserError(f"--realtime-priority must be 0 (off) to 99, got {priority}")
    if priority == 0:
        return {"policy": "ordinary", "priority": 0, "note": "ordinary scheduler (--realtime-priority 0)"}
    refused = fifo_refusal(priority)
    if refused is not None:
        return {"policy": "ordinary", "priority": 0,
                "note": f"ordinary scheduler: SCHED_FIFO {priority} refused ({refused}; it needs root, "
                        "CAP_SYS_NICE or `ulimit -r` of at least the priority)"}
    return {"policy": "SCHED_FIFO", "priority": priority, "note": f"SCHED_FIFO at priority {priority}"}


def _recorded(svc: Any, session_id: str, timeout: float, lake: Any = None, *, query_timeout: float = 30.0) -> dict:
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


def _print_recording(rec: dict | None, lake: Any) -> None:
    """The recording lines of ``up`` and ``session``: where the file and its report are."""
    if rec and not rec.get("indexed") and rec.get("note"):
        _progress(rec["note"])
    if not rec or not rec.get("indexed"):
        return
    print(f"recorded {rec['messages']} messages ({rec['bytes'] / 1e6:.1f} MB, {rec['lost']} lost) to {rec['path']} "
          f"under the lake root; indexed in the catalog")
    if rec.get("report"):
        where = lake.absolute(rec["report"]) if lake is not None else f"{rec['report']} under the lake root"
        print(f"report: {where}")
    elif rec.get("report_note"):
        print(f"report: none: {rec['report_note']}")


def _up_summary(report: dict) -> dict:
    """The JSON object of ``up``: services, per-stream counts, latency, metrics."""
    services = report["services"]
    signal = f"{report.get('session', {}).get('inputs', 'eeg')}/raw"  # the stream preprocessing decodes
    pairs = {
        signal: ("acquisition", "preprocessing"),
        "tracker/raw": ("acquisition", "preprocessing"),
        "features": ("preprocessing", "decoder"),
        "decoder/position": ("decoder", "controller"),
        "robot/command": ("controller", "simulator"),
        "robot/joint_state": ("simulator", "controller"),
    }
    streams = {}
    for stream, (pub, sub) in pairs.items():
        sent = services.get(pub, {}).get("streams", {}).get(f"{stream} (out)", {})
        got = services.get(sub, {}).get("streams", {}).get(f"{stream} (in)", {})
        if sent or got:
            entry = {"sent": sent.get("messages", 0), "received": got.get("messages", 0)}
            # Every stream of the chain is reliable + block, so a gap is a loss, except where the
            # consumer keeps the newest only (the controller's joint states, a ring of one): there a
            # state that a newer one replaced before it was read is superseded, by design.
            entry["lost"] = got.get("lost", 0)
            if got.get("superseded"):
                entry["superseded"] = got["superseded"]
            streams[stream] = entry
    cmd = services.get("simulator", {}).get("streams", {}).get("robot/command (in)", {})
    # Where the time goes, hop by hop along the real-time path: acquisition stamp -> receipt at each
    # service, the last hop alone (publisher's send -> receipt) and the service's own handler.
    hops = {}
    for stream, at in ((signal, "preprocessing"), ("features", "decoder"), ("decoder/position", "controller"),
                       ("robot/command", "simulator")):
        got = services.get(at, {}).get("streams", {}).get(f"{stream} (in)", {})
        if got:
            hops[stream] = {"at": at, **{f"{name}_{q}_ms": got[f"{field}_{q}_ms"]
                                         for name, field in (("acq", "acq_latency"), ("hop", "latency"), ("handler", "handler"))
                                         for q in ("p50", "p99")}}
    return {
        "router": report["router"],
        "arm": report.get("session", {}).get("arm"),
        "scheduling": report.get("scheduling"),
        "services": {n: {"pid": s.get("pid"), "host": s.get("host"), "model_version": s.get("model_version"),
                         **({"error": s["error"]} if "error" in s else {})} for n, s in services.items()},
        "streams": streams,
        "latency_ms": {"p50": cmd.get("acq_latency_p50_ms", float("nan")), "p99": cmd.get("acq_latency_p99_ms", float("nan")),
                       "from": "eeg/raw at acquisition", "to": "robot/command at the simulator", "hops": hops},
        "metrics": {k: report["session"]["test"][k] for k in ("cc", "rmse_cm", "window_rmse_cm", "lag_ms", "reference", "raw")
                    if k in report["session"].get("test", {})},
        "recording": report.get("recording"),
        "exit_codes": report.get("exit_codes", {}),
    }
