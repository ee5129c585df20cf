"""``neurogaze session`` (``python -m services.session``): run one session with services already up.

Calibration (two recordings with the tracker), fit, model announcement, test phase, Table I's metrics
for the trial (see :mod:`services.session.conductor`); with a recorder and a catalog owner on the
bus, where the session was recorded and its report.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from services.session.conductor import SessionError, progress, run_session, session_recording

__all__ = ["add_session_arguments", "main", "parser", "print_recording", "print_table", "run_args"]


def add_session_arguments(p: argparse.ArgumentParser) -> None:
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


def print_table(report: dict) -> None:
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


def print_recording(rec: dict | None, lake: Any) -> None:
    """The recording lines of ``up`` and ``session``: where the file and its report are."""
    if rec and not rec.get("indexed") and rec.get("note"):
        progress(rec["note"])
    if not rec or not rec.get("indexed"):
        return
    print(f"recorded {rec['messages']} messages ({rec['bytes'] / 1e6:.1f} MB, {rec['lost']} lost) to {rec['path']} "
          f"under the lake root; indexed in the catalog")
    if rec.get("report"):
        where = lake.absolute(rec["report"]) if lake is not None else f"{rec['report']} under the lake root"
        print(f"report: {where}")
    elif rec.get("report_note"):
        print(f"report: none: {rec['report_note']}")


def parser() -> argparse.ArgumentParser:
    from shared.service.config import add_config_arguments

    p = argparse.ArgumentParser(prog="neurogaze session",
                                description="run a session (calibration, fit, test) with services already running")
    add_session_arguments(p)
    add_config_arguments(p)
    return p


def run_args(args: argparse.Namespace) -> int:
    """Run the session ``args`` describe; a :class:`SessionError` (or a bad config or bus) propagates."""
    from shared.service import Service
    from shared.service.bus import BusError
    from shared.service.config import ConfigError, config_from_args

    try:
        config = config_from_args(args)
        with Service("session", config) as svc:
            report = run_session(svc, args)
            recording, lake = session_recording(svc, config, report["session_id"], args.timeout)
    except (ConfigError, BusError) as exc:
        raise SessionError(str(exc)) from None
    print_table(report)
    print_recording(recording, lake)
    if recording is not None:
        report["recording"] = recording
    if args.json:
        print(json.dumps(report))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        return run_args(args)
    except SessionError as exc:
        print(f"neurogaze session: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
