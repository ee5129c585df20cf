"""The report of a recorded session, from its MCAP file alone, written beside it.

For ``<root>/<subject>/<day>/<session>.mcap`` the report is the folder
``<root>/<subject>/<day>/<session>.report/`` holding ``report.html``, ``positions.png`` and
``window_rmse.png`` (:mod:`shared.session_report` draws them).  A folder rather than loose files,
so the HTML and its figures move together; ``.report`` never matches the lake's ``*.mcap`` files.
:func:`report_dir` and :func:`report_html` give the paths, so nothing needs storing to find a
session's report: it is where its recording is.

What is read (:func:`read_test_phase`):

* the ``session`` and ``phase`` metadata records (the summary: a seek each); a file without a
  ``test`` phase has nothing to report (:class:`ReportError`);
* the messages of ``/decoder/position``, ``/tracker/raw``, ``/anchors`` and ``/session/events``
  logged within the test phase (the chunk index skips the rest of the file; a margin of
  :data:`TIME_MARGIN_NS` either side, since phase times are the session host's clock and log times
  the acquisition's);
* the samples scored: the acquisition indices ``[first_index, end_index)`` that the live session
  put in its test ``PHASE_END`` event, else those between the ``PHASE_START`` and ``PHASE_END``
  events' sample indices, else every decoded position logged within the phase;
* the decoded and tracked positions at the indices both have, the tracker low-passed by
  :func:`shared.pipeline.filter_positions` with the position filter of the model that decoded them
  (its attachment ``model-<version>.json``; the default order 3 at 3 Hz if the file lacks it): the
  same reference :func:`shared.live.session.score_test` scores against, so the report's metrics are
  the live session's;
* the RMSE per minute of the ``PHASE_END`` event (``window_rmse_cm``; older files: computed by the
  report), the drift checks (``Anchor`` messages whose samples overlap the phase) and the session's
  events.

``python -m storage.session_report FILE.mcap [--out DIR] [--nice N]`` makes one; the recorder runs
it as a child process after each finished file (:class:`ReportProcess`); ``neurogaze lake report
SESSION`` finds the file in the catalog.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from shared import messages
from storage.lake import FINISHED_SUFFIX, LakeError
from storage.mcap_reader import ReadError, last, read_summary
from storage.session_log import FORMAT

__all__ = ["REPORT_SUFFIX", "REPORT_FILE", "TIME_MARGIN_NS", "ReportError", "DriftCheck", "TestPhase",
           "report_dir", "report_html", "read_test_phase", "make_session_report", "ReportProcess", "main"]

REPORT_SUFFIX = ".report"
REPORT_FILE = "report.html"
TIME_MARGIN_NS = 30 * 10**9
_TOPICS = ("/decoder/position", "/tracker/raw", "/anchors", "/session/events")


class ReportError(LakeError):
    """A session file that cannot have a report (no test phase, no decoded positions), said in one line."""


def report_dir(mcap_path: str | os.PathLike[str]) -> Path:
    """``<session>.report`` beside ``<session>.mcap`` (relative paths stay relative)."""
    p = Path(mcap_path)
    stem = p.name[: -len(FINISHED_SUFFIX)] if p.name.endswith(FINISHED_SUFFIX) else p.stem
    return p.with_name(stem + REPORT_SUFFIX)


def report_html(mcap_path: str | os.PathLike[str]) -> Path:
    """``<session>.report/report.html`` beside ``<session>.mcap``."""
    return report_dir(mcap_path) / REPORT_FILE


@dataclass(frozen=True)
class DriftCheck:
    """One ``Anchor`` of the test phase: the point looked at over samples ``[first_index, end_index)``."""

    check_id: int
    first_index: int
    end_index: int
    point_m: tuple[float, float, float]
    source: str


@dataclass
class TestPhase:
    """What a session file holds about its test phase, ready to draw."""

    path: Path
    session: dict[str, str]
    index: np.ndarray                 # (N,) acquisition sample indices scored
    decoded_m: np.ndarray             # (N, 3)
    actual_m: np.ndarray | None       # (N, 3) tracker low-passed like score_test's reference; None: no tracker
    rate_hz: float
    window: tuple[int, int]           # the sample indices [first, end) of the phase
    model_version: str
    position_filter: Any              # shared.pipeline.FilterSpec
    windows: list[dict] | None        # window_rmse_cm of the PHASE_END event, if it carried them
    drift_checks: list[DriftCheck] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _corruption() -> tuple[type[BaseException], ...]:
    from mcap.exceptions import McapError

    errors: list[type[BaseException]] = [McapError, OSError, ValueError, EOFError, struct.error, MemoryError]
    try:
        import zstandard

        errors.append(zstandard.ZstdError)
    except ImportError:  # lz4-only installs
        pass
    return tuple(errors)


def _messages(path: Path, start_ns: int | None, end_ns: int | None) -> Iterator[tuple[str, int, Any]]:
    """(topic, log time, decoded message) of :data:`_TOPICS` logged in ``[start_ns, end_ns]``."""
    from mcap.reader import make_reader

    kinds: dict[int, type] = {}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            for schema, channel, message in reader.iter_messages(topics=list(_TOPICS), starting_at=start_ns,
                                                                 ending_at=end_ns, log_time_order=True):
                kind = kinds.get(channel.id)
                if kind is None:
                    if schema is None:
                        raise ReadError(f"{path}: channel {channel.topic} has no schema")
                    kind = kinds[channel.id] = messages.message_type(schema.name)
                yield channel.topic, int(message.log_time), messages.decode(kind, message.data, key=channel.topic)
    except (ReadError, GeneratorExit):
        raise
    except messages.MessageError as exc:
        raise ReadError(f"{path}: {exc}") from None
    except _corruption() as exc:
        raise ReadError(f"{path} cannot be read ({type(exc).__name__}: {exc})") from None


def _detail(text: str) -> dict[str, Any]:
    try:
        value = json.loads(text) if text else {}
    except json.JSONDecodeError:
        return {}
    return value if isinstance(value, dict) else {}


def _valid_windows(value: Any) -> list[dict] | None:
    """``window_rmse_cm`` of an event's detail if it has the shape of :func:`shared.metrics.window_rmse`."""
    if not isinstance(value, list) or not value:
        return None
    try:
        return [{"start_s": float(w["start_s"]), "end_s": float(w["end_s"]), "samples": int(w["samples"]),
                 "rmse_cm": {a: float(w["rmse_cm"][a]) for a in ("x", "y", "z")}} for w in value]
    except (KeyError, TypeError, ValueError):
        return None


def _position_filter(path: Path, version: str) -> tuple[Any, str | None]:
    """The position filter of model ``version`` from its attachment; the default and a note if absent."""
    from mcap.reader import make_reader

    from shared.pipeline import FilterSpec

    default = FilterSpec(3, 3.0)
    wanted = f"model-{version}.json"
    try:
        with open(path, "rb") as f:
            for attachment in make_reader(f).iter_attachments():
                if attachment.name == wanted:
                    spec = json.loads(attachment.data)["config"]["position_filter"]
                    return FilterSpec(int(spec["order"]), float(spec["cutoff_hz"]),
                                      float(spec.get("rate_hz", default.rate_hz))), None
    except (KeyError, TypeError, ValueError) as exc:
        return default, f"the model attachment {wanted} has no readable position filter ({exc}); used order 3 at 3 Hz"
    except _corruption() as exc:
        return default, f"the attachments cannot be read ({type(exc).__name__}); used the position filter order 3 at 3 Hz"
    return default, f"the file carries no model {version!r}; the tracker was low-passed with the default order 3 at 3 Hz"


def _unique(index: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows sorted by index, each index once (the first recorded)."""
    idx, first = np.unique(index, return_index=True)
    return idx, rows[first]


def read_test_phase(path: str | os.PathLike[str]) -> TestPhase:
    """The test phase of a finished session file: scored indices, decoded and actual positions, drift
    checks, events (see the module docstring).

    Raises
    ------
    ReadError
        If the file is not a readable finished MCAP file.
    ReportError
        If it is not a neurogaze session file, has no test phase, or no decoded position in it.
    """
    from shared.pipeline import filter_positions

    p = Path(path)
    summary = read_summary(p)
    session = last(summary.records("session"))
    if session.get("format") != FORMAT:
        raise ReportError(f"{p} is not a neurogaze session file (expected a session record of {FORMAT!r})")
    sid = session.get("session_id", "") or p.stem
    test = last(r for r in summary.records("phase") if r.get("phase") == "test")
    if not test:
        raise ReportError(f"session {sid} ({p.name}) has no test phase: nothing to report")
    start_ns = int(test["start_ns"]) if test.get("start_ns") else None
    end_ns = int(test["end_ns"]) if test.get("end_ns") else None

    decoded_idx, decoded_rows, decoded_time, versions = [], [], [], []
    tracker_idx: list[np.ndarray] = []
    tracker_rows: list[np.ndarray] = []
    anchors: dict[tuple[int, int], DriftCheck] = {}
    phase_start = phase_end = None
    events: list[tuple[int, Any]] = []
    lo = None if start_ns is None else start_ns - TIME_MARGIN_NS
    hi = None if end_ns is None else end_ns + TIME_MARGIN_NS
    for topic, log_ns, msg in _messages(p, lo, hi):
        h = msg.header
        if topic == "/decoder/position":
            decoded_idx.append(h.sample_index)
            decoded_rows.append((msg.x_m, msg.y_m, msg.z_m))
            decoded_time.append(log_ns)
            versions.append(msg.model_version)
        elif topic == "/tracker/raw":
            block = messages.block_array(msg)
            tracker_idx.append(np.arange(h.sample_index, h.sample_index + block.shape[0], dtype=np.int64))
            tracker_rows.append(block)
        elif topic == "/anchors":
            key = (int(msg.check_id), int(h.sample_index))
            anchors.setdefault(key, DriftCheck(int(msg.check_id), int(h.sample_index), int(msg.end_index),
                                               (float(msg.x_m), float(msg.y_m), float(msg.z_m)), msg.source))
        elif topic == "/session/events":
            if h.session_id and h.session_id != sid:
                continue
            events.append((log_ns, msg))
            if msg.phase == "test" and msg.kind == messages.EventKind.PHASE_START:
                phase_start = msg
            elif msg.phase == "test" and msg.kind == messages.EventKind.PHASE_END:
                phase_end = msg

    index = np.asarray(decoded_idx, dtype=np.int64)
    rows = np.asarray(decoded_rows, dtype=np.float64).reshape(-1, 3)
    times = np.asarray(decoded_time, dtype=np.int64)
    detail = _detail(phase_end.detail_json) if phase_end is not None else {}
    # Which samples were the test phase: as the live session scored them, else as its events say.
    if isinstance(detail.get("first_index"), int) and isinstance(detail.get("end_index"), int):
        window = (int(detail["first_index"]), int(detail["end_index"]))
    elif phase_start is not None and phase_end is not None and \
            phase_end.header.sample_index > phase_start.header.sample_index:
        window = (int(phase_start.header.sample_index) + 1, int(phase_end.header.sample_index) + 1)
    else:
        inside = (times >= (start_ns or 0)) & (times <= (end_ns if end_ns is not None else np.iinfo(np.int64).max))
        window = (int(index[inside].min()), int(index[inside].max()) + 1) if inside.any() else (0, 0)
    keep = (index >= window[0]) & (index < window[1])
    if int(keep.sum()) < 2:
        raise ReportError(f"session {sid} ({p.name}): its test phase holds {int(keep.sum())} decoded positions; "
                          "a report needs at least two")
    d_idx, D = _unique(index[keep], rows[keep])
    version = str(detail.get("model_version") or Counter(v for v, k in zip(versions, keep) if k).most_common(1)[0][0])
    spec, note = _position_filter(p, version)
    notes = [note] if note else []
    actual = None
    if tracker_idx:
        t_idx, Z = _unique(np.concatenate(tracker_idx), np.concatenate(tracker_rows))
        common, pd, pz = np.intersect1d(d_idx, t_idx, assume_unique=True, return_indices=True)
        if common.size >= 2:
            d_idx, D, actual = common, D[pd], filter_positions(Z[pz], spec)
    if actual is None:
        notes.append("no tracker positions in the test phase (no ground truth): decoded positions only")
    checks = sorted((a for a in anchors.values() if a.first_index < window[1] and a.end_index > window[0]),
                    key=lambda a: (a.first_index, a.check_id))
    listed = []
    for log_ns, msg in events:
        try:
            kind = messages.EventKind.name(msg.kind)
        except messages.MessageError:
            kind = str(msg.kind)
        listed.append({"event": kind, "phase": msg.phase, "trial": int(msg.trial),
                       "sample_index": int(msg.header.sample_index),
                       "s from the test phase's start": None if start_ns is None else round((log_ns - start_ns) / 1e9, 3)})
    return TestPhase(path=p, session=session, index=d_idx, decoded_m=D, actual_m=actual, rate_hz=spec.rate_hz,
                     window=window, model_version=version, position_filter=spec,
                     windows=_valid_windows(detail.get("window_rmse_cm")) if actual is not None else None,
                     drift_checks=checks, events=listed, notes=notes)


def _iso(ns: str) -> str:
    if not ns.isdigit() or int(ns) == 0:
        return ""
    return datetime.fromtimestamp(int(ns) / 1e9, tz=timezone.utc).isoformat(timespec="seconds")


def make_session_report(path: str | os.PathLike[str], out_dir: str | os.PathLike[str] | None = None) -> Path:
    """Write the report of the session file ``path`` into ``out_dir`` (default :func:`report_dir`);
    returns the ``report.html`` written.

    Raises
    ------
    ReadError, ReportError
        As :func:`read_test_phase`; OSError if the folder cannot be written.
    """
    from shared.session_report import write_session_report

    phase = read_test_phase(path)
    first = int(phase.index[0])
    t_s = (phase.index - first) / phase.rate_hz
    anchors = [((a.first_index - first) / phase.rate_hz, (a.end_index - first) / phase.rate_hz, a.point_m)
               for a in phase.drift_checks]
    s = phase.session
    spec = phase.position_filter
    meta: dict[str, Any] = {
        "session_id": s.get("session_id", ""), "subject": s.get("subject", ""), "experiment": s.get("experiment", ""),
        **({"arm": s["arm"] or "none announced"} if "arm" in s else {}),  # files from before issue 18 have none
        "site": s.get("site", ""), "started": _iso(s.get("start_ns", "")), "recording": phase.path.name,
        "model": phase.model_version,
        "test phase samples (acquisition index)": f"{phase.window[0]} to {phase.window[1] - 1}",
        "scored": f"{phase.index.size} of {phase.window[1] - phase.window[0]} samples have "
                  + ("a decoded and a tracked position" if phase.actual_m is not None else "a decoded position"),
        "reference": f"tracker low-passed, Butterworth order {spec.order} at {spec.cutoff_hz:g} Hz (eq. 1)",
        "per-minute RMSE": "from the session's PHASE_END event" if phase.windows is not None else "computed here",
        "notes": phase.notes, "events": phase.events,
    }
    out = Path(out_dir) if out_dir is not None else report_dir(phase.path)
    return write_session_report(out, t_s=t_s, actual_m=phase.actual_m, decoded_m=phase.decoded_m,
                                windows=phase.windows, anchors=anchors, meta=meta, rate_hz=phase.rate_hz)


class ReportProcess:
    """Makes reports in child processes (``python -m storage.session_report FILE --nice N``), one at a time.

    What the recorder uses after each finished file: the plotting shares neither its GIL nor its
    fate (a child that crashes, hangs or runs out of memory costs a report, never a recording).
    """

    def __init__(self, *, timeout_s: float = 600.0, nice: int = 10) -> None:
        self.timeout_s = timeout_s
        self.nice = nice
        self._child: subprocess.Popen | None = None

    def make(self, path: str | os.PathLike[str]) -> Path:
        """The report of ``path`` (its ``report.html``); ReportError saying why there is none."""
        cmd = [sys.executable, "-m", "storage.session_report", str(path), "--nice", str(self.nice)]
        try:
            self._child = child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        except OSError as exc:
            raise ReportError(f"cannot start {cmd[0]}: {exc}") from None
        try:
            out, err = child.communicate(timeout=self.timeout_s)
        except subprocess.TimeoutExpired:
            child.kill()
            child.communicate()
            raise ReportError(f"no report of {path} within {self.timeout_s:g} s") from None
        finally:
            self._child = None
        if child.returncode != 0 or not out.strip():
            last_line = (err.strip().splitlines() or [f"exit code {child.returncode}"])[-1]
            raise ReportError(last_line.removeprefix("error: "))
        return Path(out.strip().splitlines()[-1])

    def stop(self) -> None:
        """Kill the child making a report, if any."""
        child = self._child
        if child is not None and child.poll() is None:
            child.kill()


def main(argv: list[str] | None = None) -> int:
    """``python -m storage.session_report FILE.mcap [--out DIR] [--nice N]``: print the report's path."""
    p = argparse.ArgumentParser(prog="python -m storage.session_report", description=main.__doc__)
    p.add_argument("file", help="a finished session file (.mcap)")
    p.add_argument("--out", metavar="DIR", help=f"folder of the report (default: <session>{REPORT_SUFFIX} beside the file)")
    p.add_argument("--nice", type=int, default=0, metavar="N", help="lower this process's priority by N first")
    args = p.parse_args(argv)
    if args.nice:
        os.nice(args.nice)
    try:
        print(make_session_report(args.file, args.out))
    except (LakeError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
