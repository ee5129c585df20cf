"""The catalog rows of one session file, from its summary and metadata records alone.

:func:`recording_facts` turns a :class:`storage.mcap_reader.FileSummary` into the rows the catalog
tables hold for that file (``recordings``, ``streams``, ``phases``, ``trials``, ``models``,
``evaluations``); ``sessions`` and ``subjects`` are aggregated from them in SQL.  Nothing else is
consulted, so ``neurogaze lake index`` rebuilds the same catalog from the files on any machine.
No database code here: the rows are plain dicts keyed by column name.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from shared.metrics import AXES
from storage.mcap_reader import FileSummary, last, read_summary
from storage.session_log import FORMAT

__all__ = ["RecordingFacts", "recording_facts", "read_facts", "parse_created_ns"]

Row = dict[str, Any]


@dataclass
class RecordingFacts:
    """The rows of one file, per catalog table."""

    path: str
    session_id: str
    recordings: list[Row] = field(default_factory=list)
    streams: list[Row] = field(default_factory=list)
    phases: list[Row] = field(default_factory=list)
    trials: list[Row] = field(default_factory=list)
    models: list[Row] = field(default_factory=list)
    evaluations: list[Row] = field(default_factory=list)

    def tables(self) -> dict[str, list[Row]]:
        """Table name -> rows."""
        return {"recordings": self.recordings, "streams": self.streams, "phases": self.phases,
                "trials": self.trials, "models": self.models, "evaluations": self.evaluations}


def _int(value: str | None, default: int | None = 0) -> int | None:
    if value is None or value == "":
        return default
    try:
        return int(value)
    except ValueError:
        return default


def _float(value: str | None) -> float | None:
    if value is None or value == "":
        return None
    try:
        return float(value)
    except ValueError:
        return None


def _json(value: str | None) -> str | None:
    if not value:
        return None
    try:
        json.loads(value)
    except ValueError:
        return json.dumps({"unparsed": value})
    return value


def parse_created_ns(created: str) -> int | None:
    """ns since the epoch of an ISO-8601 ``created`` stamp (a model file's), or None."""
    if not created:
        return None
    try:
        stamp = datetime.fromisoformat(created.replace("Z", "+00:00"))
    except ValueError:
        return None
    if stamp.tzinfo is None:
        return None
    return int(stamp.timestamp() * 1e9)


def _span(start: int | None, end: int | None) -> float | None:
    return (end - start) / 1e9 if start is not None and end is not None else None


#: The topic whose messages show that a file from before issue 18 had a robot (then always a PA-10).
_JOINT_STATE_TOPIC = "/robot/joint_state"


def _arm(session: dict[str, str], summary: FileSummary) -> str | None:
    """The session's arm: the session record's ``arm`` (empty: none announced, None); a file from
    before issue 18 (no ``arm`` key) is a PA-10's if it holds joint states (the only arm then), else None."""
    if "arm" in session:
        return session["arm"] or None
    held = any(c.topic == _JOINT_STATE_TOPIC and c.messages > 0 for c in summary.channels)
    return "pa10" if held else None


def recording_facts(summary: FileSummary, relative_path: str) -> RecordingFacts:
    """The catalog rows of one file.

    Parameters
    ----------
    summary
        The file's summary (:func:`storage.mcap_reader.read_summary`).
    relative_path
        The path as the catalog stores it (relative to the lake root).

    Raises
    ------
    ValueError
        If the file is not a neurogaze session file (no ``session`` record of a known format).
    """
    session = last(summary.records("session"))
    if session.get("format") != FORMAT:
        got = session.get("format") if session else "no session record"
        raise ValueError(f"{summary.path} is not a neurogaze session file ({got!r}; expected {FORMAT!r})")
    sid = session.get("session_id", "")
    recording = last(summary.records("recording"))
    software = last(summary.records("software"))
    config = last(summary.records("configuration"))
    start_ns = _int(session.get("start_ns"), None) or (summary.start_ns or None)
    end_ns = _int(recording.get("end_ns"), None) or (summary.end_ns or None)
    stat = summary.path.stat()
    facts = RecordingFacts(path=relative_path, session_id=sid)
    facts.recordings.append({
        "path": relative_path,
        "session_id": sid,
        "subject": session.get("subject", ""),
        "experiment": session.get("experiment", ""),
        "site": session.get("site", ""),
        "start_ns": start_ns,
        "end_ns": end_ns,
        "started_at": start_ns,
        "ended_at": end_ns,
        "bytes": summary.size,
        "messages": summary.messages,
        "chunks": summary.chunks,
        "compression": ",".join(summary.compression),
        "library": summary.library,
        "software_version": software.get("neurogaze", ""),
        "end_reason": recording.get("end_reason", ""),
        "recovered": recording.get("recovered") == "true",
        "malformed": _int(recording.get("malformed")),
        "outside_session": _int(recording.get("outside_session")),
        "other_session": _int(recording.get("other_session")),
        "unknown_key": _int(recording.get("unknown_key")),
        "arm": _arm(session, summary),
        "session_config": _json(config.get("session")),
        "recorder_config": _json(config.get("recorder")),
        "file_size": stat.st_size,
        "file_mtime_ns": stat.st_mtime_ns,
    })
    counts = {c.topic: c for c in summary.channels}
    seen_topics = set()
    for s in summary.records("stream"):
        topic = s.get("topic", "")
        seen_topics.add(topic)
        facts.streams.append({
            "path": relative_path, "session_id": sid, "topic": topic, "key": s.get("key", ""),
            "message_type": s.get("message_type", ""),
            "messages": _int(s.get("messages")), "samples": _int(s.get("samples")),
            "lost": _int(s.get("lost")), "reordered": _int(s.get("reordered")),
            "duplicates": _int(s.get("duplicates")), "restarts": _int(s.get("restarts")),
            "skipped_samples": _int(s.get("skipped_samples")),
            "first_sample_index": _int(s.get("first_sample_index"), None),
            "last_sample_index": _int(s.get("last_sample_index"), None),
        })
    for topic, channel in counts.items():  # channels without a stream record: counts from statistics
        if topic not in seen_topics:
            facts.streams.append({
                "path": relative_path, "session_id": sid, "topic": topic, "key": channel.key,
                "message_type": channel.message_type, "messages": channel.messages,
                "samples": channel.messages, "lost": 0, "reordered": 0, "duplicates": 0, "restarts": 0,
                "skipped_samples": 0, "first_sample_index": None, "last_sample_index": None,
            })
    phases: dict[str, Row] = {}
    for p in summary.records("phase"):
        start, end = _int(p.get("start_ns"), None), _int(p.get("end_ns"), None)
        phases[p.get("phase", "")] = {
            "path": relative_path, "session_id": sid, "phase": p.get("phase", ""),
            "start_ns": start, "end_ns": end, "started_at": start, "ended_at": end, "duration_s": _span(start, end),
        }
    facts.phases.extend(phases.values())
    trials: dict[tuple[str, int], Row] = {}
    for t in summary.records("trial"):
        start, end = _int(t.get("start_ns"), None), _int(t.get("end_ns"), None)
        key = (t.get("phase", ""), _int(t.get("trial")) or 0)
        trials[key] = {
            "path": relative_path, "session_id": sid, "phase": key[0], "trial": key[1],
            "start_ns": start, "end_ns": end, "started_at": start, "ended_at": end, "duration_s": _span(start, end),
        }
    facts.trials.extend(trials.values())
    models: dict[str, Row] = {}
    for m in summary.records("model"):
        version = m.get("model_version", "")
        if not version:
            continue
        models[version] = {
            "model_version": version, "subject": m.get("subject", ""),
            "trained_on_session": m.get("trained_on_session", ""),
            "trained_at": parse_created_ns(m.get("created", "")),
            "model_order": _int(m.get("order"), None), "n_inputs": _int(m.get("n_inputs"), None),
            "n_outputs": _int(m.get("n_outputs"), None), "sha256": m.get("sha256", ""),
            "media_type": m.get("media_type", ""), "hyperparameters": _json(m.get("hyperparameters")),
            "attachment": m.get("attachment", ""), "path": relative_path, "first_seen_session": sid,
        }
    facts.models.extend(models.values())
    evaluations: dict[tuple[str, int, str, str], Row] = {}
    for e in summary.records("evaluation"):
        phase, trial, version = e.get("phase", ""), _int(e.get("trial")) or 0, e.get("model_version", "")
        for axis in AXES:
            evaluations[(phase, trial, version, axis)] = {
                "path": relative_path, "session_id": sid, "phase": phase, "trial": trial,
                "model_version": version, "axis": axis,
                "cc": _float(e.get(f"cc_{axis}")), "rmse_m": _float(e.get(f"rmse_m_{axis}")),
                "lag_ms": _float(e.get(f"lag_ms_{axis}")), "reference": e.get("reference") or None,
            }
    facts.evaluations.extend(evaluations.values())
    return facts


def read_facts(path: str | Path, relative_path: str) -> RecordingFacts:
    """:func:`recording_facts` of the file at ``path`` (ReadError if it is not a finished file)."""
    return recording_facts(read_summary(path), relative_path)
