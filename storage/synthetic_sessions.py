"""Synthetic subject sessions recorded into the lake as a live session would leave them.

:func:`record_session` writes one session file through the recorder's own logic
(:class:`storage.recorder.Recorder`, fed in-process with stamped messages, as on the bus): stream
descriptions, ``SESSION_START``, a calibration phase of two trials (the paper's training phase), a
test phase of one trial, ``SESSION_END``; EEG, EMG (when the arm moves) and the tracker on the 500 Hz
clock in blocks of ``block_s``.  When a model is given (:func:`record_recording`), the session is one
that decoded with it: the model is announced (and so attached to the file), and the test trial's end
carries the caller's Table I metrics of that model on the test phase
(:func:`shared.study.score_test_phase`; storage records scores, it does not compute them), which the
catalog indexes as an evaluation.

This is how the study writes its sessions to a lake (``neurogaze study --lake``), and how the
trainer's tests build lakes of months of sessions in seconds instead of running them live.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any


from shared import keys, messages
from shared.dsp import EEG_RATE
from shared.study import GAP_S, Recording500, record_500hz, session_seconds, session_windows
from shared.synthetic import SubjectConfig
from storage.lake import Lake, LakeError
from storage.recorder import Recorder, RecorderOptions

__all__ = ["SessionSpec", "record_session", "record_recording", "record_study", "lake_source", "synthetic_recording"]

_NS_PER_SAMPLE = int(1e9 / EEG_RATE)


@dataclass(frozen=True)
class SessionSpec:
    """One synthetic session: who, which experiment, when, and how long each phase lasts.

    ``start_ns`` is the session's start on the acquisition clock (it also decides the lake folder's
    date); ``month`` is the synthetic subject's session (cap placement) and ``seed`` its recording.
    """

    session_id: str
    subject: str
    experiment: str = "I"
    month: float = 0.0
    seed: int = 1
    start_ns: int = 1_767_225_600 * 10**9  # 2026-01-01
    calibration_s: float = 60.0
    test_s: float = 30.0
    eeg_rate: float = 500.0
    gap_s: float = GAP_S  # between trials, as a live session's phase changes take


class _Feed:
    """Stamps headers per key (publisher id, sequence numbers, send time) as our publishers do."""

    def __init__(self, recorder: Recorder, site: str) -> None:
        self.recorder, self.site = recorder, site
        self.seq: dict[str, int] = {}
        self.ids: dict[str, int] = {}

    def put(self, stream: str, msg: Any) -> None:
        key = keys.key(self.site, stream)
        if key not in self.ids:
            self.ids[key] = int.from_bytes(os.urandom(8), "little") or 1
            self.seq[key] = 0
        h = msg.header
        h.seq = self.seq[key]
        self.seq[key] += 1
        h.publisher_id = self.ids[key]
        h.send_time_ns = h.acq_time_ns + 200_000
        self.recorder.on_sample(key, messages.encode(msg), h.send_time_ns + 100_000)


def record_recording(lake: Lake, spec: SessionSpec, rec: Recording500, *, model_payload: bytes | None = None,
                     test_metrics: dict[str, Any] | None = None, site: str = "lab1", block_s: float = 0.1) -> Path:
    """Write ``rec`` (calibration then test, per ``spec``'s lengths) as session ``spec.session_id``.

    With ``model_payload`` the session announces that model; ``test_metrics`` (the caller's scores of
    it on the test phase, :func:`shared.study.score_test_phase`: storage records them, it does not
    score) go on the test trial's end, as a live session files them.  Returns the finished file's path.

    Raises
    ------
    LakeError
        If the recording is shorter than the phases, or the lake cannot be written.
    """
    from storage.registry import model_announcement

    windows = session_windows(spec.calibration_s, spec.test_s, spec.gap_s)
    gap = int(round(spec.gap_s * EEG_RATE))
    n = rec.eeg.shape[0]
    if n < windows[-1][3]:
        raise LakeError(f"the recording has {n} samples; session {spec.session_id} needs {windows[-1][3]}")
    t0 = spec.start_ns

    def t(index: int) -> int:
        return t0 + index * _NS_PER_SAMPLE

    end_index = windows[-1][3] + gap
    recorder = Recorder(lake, site, RecorderOptions(fsync=False, min_free_mb=0), clock_ns=lambda: t(end_index) + 10**9)
    recorder.start()
    feed = _Feed(recorder, site)
    E = messages.EventKind

    def event(kind: int, index: int, **fields: Any) -> None:
        msg = messages.SessionEvent(kind=kind, subject=spec.subject, experiment=spec.experiment, **fields)
        msg.header.session_id = spec.session_id
        msg.header.sample_index = index
        msg.header.acq_time_ns = t(index)
        feed.put("session/events", msg)

    streams = [("eeg", messages.EegBlock, rec.eeg, rec.eeg_labels), ("tracker", messages.TrackerBlock, rec.positions, ["x", "y", "z"])]
    if rec.emg is not None:
        streams.insert(1, ("emg", messages.EmgBlock, rec.emg, rec.emg_labels))
    for name, kind, _, labels in streams:
        info = messages.stream_info(kind, labels, sample_rate_hz=EEG_RATE, source=f"synthetic:{spec.subject}/{spec.experiment}")
        info.header.acq_time_ns = t0
        feed.put(f"{name}/info", info)
    event(E.SESSION_START, 0, detail_json=json.dumps({"calibration_s": spec.calibration_s, "test_s": spec.test_s,
                                                      "synthetic": {"month": spec.month, "seed": spec.seed}}))
    metrics = None
    if model_payload is not None:
        msg = model_announcement(model_payload, subject=spec.subject, trained_on_session="")
        msg.header.session_id = spec.session_id
        msg.header.acq_time_ns = t0
        feed.put("model/announce", msg)
        if test_metrics is not None:
            metrics = {"metrics": test_metrics, "model_version": msg.model_version}
    elif test_metrics is not None:
        raise ValueError("test_metrics are a model's scores: give the model_payload they belong to")
    block = max(1, int(round(block_s * EEG_RATE)))

    def samples(first: int, stop: int) -> None:
        for i in range(first, stop, block):
            j = min(i + block, stop)
            for name, kind, data, _ in streams:
                feed.put(f"{name}/raw", messages.sample_block(kind, data[i:j], sample_index=i, acq_time_ns=t(i)))

    cursor = 0
    phase_open = ""
    for phase, trial, start, stop in windows:
        if phase != phase_open:
            if phase_open:
                event(E.PHASE_END, cursor, phase=phase_open)
            event(E.PHASE_START, cursor, phase=phase)
            phase_open = phase
        samples(cursor, start)  # the stream runs between trials too
        event(E.TRIAL_START, start, phase=phase, trial=trial)
        samples(start, stop)
        detail = json.dumps(metrics) if (phase == "test" and metrics is not None) else ""
        event(E.TRIAL_END, stop, phase=phase, trial=trial, detail_json=detail)
        cursor = stop
    event(E.PHASE_END, cursor, phase=phase_open)
    samples(cursor, min(end_index, n))
    event(E.SESSION_END, min(end_index, n))
    path = recorder.close("session end")
    if path is None or recorder.failed is not None:
        raise LakeError(f"session {spec.session_id} was not recorded: {recorder.failed}")
    return path


def synthetic_recording(spec: SessionSpec) -> Recording500:
    """The synthetic subject's continuous recording of session ``spec`` (every phase and gap)."""
    total = session_seconds(spec.calibration_s, spec.test_s, spec.gap_s)
    config = SubjectConfig(seed=spec.seed, experiment=spec.experiment, month=spec.month, subject=spec.subject,
                           eeg_rate=spec.eeg_rate)
    return record_500hz(config, total)


def record_session(lake: Lake, spec: SessionSpec, *, site: str = "lab1") -> Path:
    """Generate the synthetic subject's session ``spec`` and record it, with no model (see
    :func:`record_recording` for a session that decoded with one)."""
    return record_recording(lake, spec, synthetic_recording(spec), site=site)


def record_study(lake: Lake, plan: Any, *, site: str = "lab1", start_ns: int = 1_767_225_600 * 10**9,
                 progress: Any = None) -> dict[str, int]:
    """Record every session of a :class:`shared.study.StudyPlan` into ``lake``, skipping those already there.

    Session ``k`` of a month's round starts ``start_ns`` + the month (30.44 days each) + ``k`` hours, so
    the catalog's drift views see the months.  Returns ``{"recorded": n, "present": n}``.
    """
    from shared.study import session_recording, study_sessions

    month_ns = 2_629_746 * 10**9
    have = {p.name.split("~")[0].removesuffix(".mcap") for p in lake.files()}
    counts = {"recorded": 0, "present": 0}
    for k, s in enumerate(study_sessions(plan)):
        if s.session_id in have:
            counts["present"] += 1
            continue
        spec = SessionSpec(s.session_id, s.subject, s.experiment, s.month, s.seed,
                           start_ns=start_ns + int(s.month * month_ns) + k * 3600 * 10**9,
                           calibration_s=plan.train_s, test_s=plan.test_s, eeg_rate=plan.eeg_rate)
        record_recording(lake, spec, session_recording(plan, s), site=site)
        counts["recorded"] += 1
        if progress is not None:
            progress(f"recorded {s.session_id}")
    return counts


def lake_source(lake: Lake, sql: Any, plan: Any) -> Any:
    """A :data:`shared.study.SessionSource` reading the study's sessions back from ``lake``.

    ``sql(query, params)`` reaches the catalog (indexed after :func:`record_study`).  The calibration
    trials and the test come from the session's phases and trials as the catalog indexed them, and the
    samples from its MCAP files.

    Raises
    ------
    LakeError
        When a session of the plan is not in the catalog.
    """
    from shared.study import SessionSamples
    from storage.retraining import load_segments, subject_sessions

    infos: dict[str, Any] = {}
    for subject in plan.subjects:
        for info in subject_sessions(sql, subject):
            infos[info.session_id] = info

    def get(session: Any, inputs: str) -> Any:
        info = infos.get(session.session_id)
        if info is None:
            raise LakeError(f"session {session.session_id} is not in the lake's catalog (record it with "
                            f"`neurogaze study --lake`, or index the lake)")
        segments = info.segments("calibration") + info.segments("test")
        data = load_segments(lake, infos, segments, inputs)
        return SessionSamples([(d.signals, d.positions) for d in data[:-1]], (data[-1].signals, data[-1].positions),
                              data[0].labels)

    return get
