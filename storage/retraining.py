"""Retraining from the lake: which recorded sessions train a candidate and which judge it, and their samples.

A recorded session (``neurogaze up`` / ``neurogaze session``) has a *calibration* phase (two trials of
signals with the tracker: the paper's training phase) and a *test* phase (signals with the tracker:
the ground truth of Table I).  A retraining job of subject B:

* trains a candidate on the calibration trials of B's newest ``train_sessions`` sessions that carry
  the model's signal (EEG or EMG) and the tracker (or on the sessions a request names);
* scores the candidate and the current model on the test phases of B's newest ``holdout_sessions``
  such sessions: data neither model was fitted on (a session's test phase never overlaps its
  calibration), so the comparison is on held-out data.

:func:`subject_sessions` reads what the catalog knows of a subject's sessions through any
``sql(query, params)`` callable (the catalog itself, or the catalog owner over Zenoh);
:func:`plan_training` chooses the segments (pure); :func:`load_segments` reads their samples from the
session files (:func:`storage.export.session_arrays`), aligned by acquisition sample index.  Storage
reads and persists: fitting a candidate on those samples and scoring models on them is the trainer's
(:mod:`services.trainer.training`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from shared.pipeline import PipelineConfig
from storage.export import session_arrays
from storage.lake import Lake

__all__ = [
    "RetrainError",
    "RetrainOptions",
    "SessionInfo",
    "Segment",
    "TrainingPlan",
    "SegmentData",
    "pipeline_config",
    "subject_sessions",
    "plan_training",
    "load_segments",
]

_SIGNAL_TOPIC = {"eeg": "/eeg/raw", "emg": "/emg/raw"}
_TRACKER_TOPIC = "/tracker/raw"
# PipelineConfig fields a job's hyper-parameters may set (the filters keep the paper's values).
_HYPERPARAMETERS = ("variance", "min_per_coordinate", "signed_correlation", "order", "min_order", "max_order",
                    "block_rows", "warmup_s", "focus", "mean_removal", "mean_time_constant_s", "targets", "lead", "lead_ms")


class RetrainError(ValueError):
    """A job that cannot be done with the data at hand (no sessions, too little data), said in one line."""


@dataclass(frozen=True)
class RetrainOptions:
    """How a job picks its data.

    Parameters
    ----------
    train_sessions
        Newest sessions whose calibration trials train the candidate.
    holdout_sessions
        Newest sessions whose test phases score both models.
    experiments
        Experiments whose sessions may be used (III has no ground truth).
    """

    train_sessions: int = 1
    holdout_sessions: int = 2
    experiments: tuple[str, ...] = ("I", "I*", "II")

    def __post_init__(self) -> None:
        if self.train_sessions < 1 or self.holdout_sessions < 1:
            raise RetrainError(f"a job needs at least one training and one held-out session, got "
                               f"{self.train_sessions} and {self.holdout_sessions}")


def pipeline_config(inputs: str, hyperparameters: dict[str, Any] | None) -> PipelineConfig:
    """The decoder configuration of a job: the paper's defaults with the given hyper-parameters.

    Raises
    ------
    RetrainError
        For a hyper-parameter that is not one of the fit's, or a value it refuses.
    """
    hyper = dict(hyperparameters or {})
    unknown = sorted(set(hyper) - set(_HYPERPARAMETERS))
    if unknown:
        raise RetrainError(f"unknown hyper-parameter(s) {', '.join(unknown)}; expected some of {', '.join(_HYPERPARAMETERS)}")
    try:
        return replace(PipelineConfig(inputs=inputs), **hyper)
    except (TypeError, ValueError) as exc:
        raise RetrainError(f"bad hyper-parameters {hyper}: {exc}") from None


@dataclass
class SessionInfo:
    """What the catalog knows of one session: files, streams, phases and trials (times in ns)."""

    session_id: str
    experiment: str
    started_ns: int
    paths: list[str] = field(default_factory=list)
    topics: set[str] = field(default_factory=set)
    phases: dict[str, tuple[int | None, int | None]] = field(default_factory=dict)
    trials: dict[tuple[str, int], tuple[int | None, int | None]] = field(default_factory=dict)

    def has(self, inputs: str) -> bool:
        return _SIGNAL_TOPIC[inputs] in self.topics and _TRACKER_TOPIC in self.topics

    def segments(self, phase: str) -> list[Segment]:
        """The trials of ``phase`` (or the whole phase when it has none), in order."""
        trials = sorted((t, span) for (p, t), span in self.trials.items() if p == phase and t > 0)
        if trials:
            return [Segment(self.session_id, phase, t, s, e) for t, (s, e) in trials]
        if phase in self.phases:
            s, e = self.phases[phase]
            return [Segment(self.session_id, phase, 0, s, e)]
        return []


@dataclass(frozen=True)
class Segment:
    """A stretch of one session: a trial of a phase (trial 0: the whole phase), [start_ns, end_ns)."""

    session_id: str
    phase: str
    trial: int
    start_ns: int | None
    end_ns: int | None


@dataclass
class TrainingPlan:
    """The segments a job trains on and the ones it scores on."""

    subject: str
    inputs: str
    training: list[Segment]
    holdout: list[Segment]

    @property
    def training_sessions(self) -> list[str]:
        return list(dict.fromkeys(s.session_id for s in self.training))

    @property
    def holdout_sessions(self) -> list[str]:
        return list(dict.fromkeys(s.session_id for s in self.holdout))


SqlFn = Callable[[str, list[Any]], Any]


def subject_sessions(sql: SqlFn, subject: str) -> list[SessionInfo]:
    """Every session of ``subject`` in the catalog, oldest first, through ``sql(query, params)``
    (returning a :class:`storage.catalog.QueryResult`)."""
    sessions = {
        r["session_id"]: SessionInfo(r["session_id"], r["experiment"], int(r["started_ns"] or 0))
        for r in sql("SELECT session_id, experiment, epoch_ns(started_at) AS started_ns FROM sessions "
                     "WHERE subject = ? ORDER BY started_at NULLS FIRST, session_id", [subject]).records()
    }
    if not sessions:
        return []
    for r in sql("SELECT session_id, path FROM recordings WHERE subject = ? ORDER BY path", [subject]).records():
        if r["session_id"] in sessions:
            sessions[r["session_id"]].paths.append(r["path"])
    for r in sql("SELECT DISTINCT st.session_id, st.topic FROM streams st JOIN sessions s USING (session_id) "
                 "WHERE s.subject = ? AND st.samples > 0", [subject]).records():
        if r["session_id"] in sessions:
            sessions[r["session_id"]].topics.add(r["topic"])
    for r in sql("SELECT p.session_id, p.phase, min(p.start_ns) AS start_ns, max(p.end_ns) AS end_ns FROM phases p "
                 "JOIN sessions s USING (session_id) WHERE s.subject = ? GROUP BY ALL", [subject]).records():
        if r["session_id"] in sessions:
            sessions[r["session_id"]].phases[r["phase"]] = (r["start_ns"], r["end_ns"])
    for r in sql("SELECT t.session_id, t.phase, t.trial, min(t.start_ns) AS start_ns, max(t.end_ns) AS end_ns FROM trials t "
                 "JOIN sessions s USING (session_id) WHERE s.subject = ? GROUP BY ALL", [subject]).records():
        if r["session_id"] in sessions:
            sessions[r["session_id"]].trials[(r["phase"], int(r["trial"]))] = (r["start_ns"], r["end_ns"])
    return sorted(sessions.values(), key=lambda s: (s.started_ns, s.session_id))


def plan_training(sessions: Sequence[SessionInfo], subject: str, inputs: str, options: RetrainOptions, *,
                  training_sessions: Iterable[str] | None = None) -> TrainingPlan:
    """Choose the training and held-out segments of a job (see the module docstring).

    Raises
    ------
    RetrainError
        When the subject has no usable session for training or for scoring (the text says which).
    """
    usable = [s for s in sessions if s.experiment in options.experiments and s.has(inputs)]
    what = f"subject {subject}'s {inputs.upper()} sessions (experiments {', '.join(options.experiments)}, with the tracker)"
    if training_sessions is not None:
        asked = list(training_sessions)
        by_id = {s.session_id: s for s in usable}
        missing = [sid for sid in asked if sid not in by_id]
        if missing:
            raise RetrainError(f"session(s) {', '.join(missing)} are not among {what}")
        chosen = [by_id[sid] for sid in asked]
    else:
        calibrated = [s for s in usable if s.segments("calibration")]
        chosen = calibrated[-options.train_sessions:]
    training = [seg for s in chosen for seg in s.segments("calibration")]
    if not training:
        raise RetrainError(f"none of {what} has a calibration phase to train on ({len(usable)} usable of {len(sessions)})")
    tested = [s for s in usable if s.segments("test")]
    holdout = [seg for s in tested[-options.holdout_sessions:] for seg in s.segments("test")]
    if not holdout:
        raise RetrainError(f"none of {what} has a test phase to score the candidate on")
    return TrainingPlan(subject, inputs, training, holdout)


@dataclass
class SegmentData:
    """The samples of one segment on the 500 Hz clock: signals (N, K) with their labels, positions (N, 3) m."""

    segment: Segment
    signals: np.ndarray
    labels: list[str]
    positions: np.ndarray


def _stretch(stream: Any, start_ns: int | None, end_ns: int | None) -> np.ndarray:
    keep = np.ones(stream.n_samples, dtype=bool)
    if start_ns is not None:
        keep &= stream.time_ns >= start_ns
    if end_ns is not None:
        keep &= stream.time_ns < end_ns
    return keep


def load_segments(lake: Lake, sessions: dict[str, SessionInfo], segments: Sequence[Segment], inputs: str,
                  *, min_samples: int = 100) -> list[SegmentData]:
    """Read the signal and tracker samples of ``segments`` from their sessions' files.

    Samples are matched by acquisition sample index; within a segment only the longest run without a
    gap is kept (a gap would break the filters' continuity, eqs. 1-2).

    Raises
    ------
    RetrainError
        When a segment's files cannot be read or hold fewer than ``min_samples`` matched samples.
    """
    from storage.lake import LakeError
    from storage.mcap_reader import ReadError

    cache: dict[str, Any] = {}
    out = []
    for seg in segments:
        info = sessions[seg.session_id]
        if seg.session_id not in cache:
            try:
                cache[seg.session_id] = session_arrays([lake.absolute(p) for p in info.paths], seg.session_id)
            except (ReadError, LakeError, OSError) as exc:
                raise RetrainError(f"cannot read session {seg.session_id}: {exc}") from None
        arrays = cache[seg.session_id]
        signal, tracker = arrays.streams.get(inputs), arrays.streams.get("tracker")
        if signal is None or tracker is None:
            raise RetrainError(f"session {seg.session_id} has no {inputs.upper()} or tracker samples in its files")
        ks, kt = _stretch(signal, seg.start_ns, seg.end_ns), _stretch(tracker, seg.start_ns, seg.end_ns)
        common, pa, pb = np.intersect1d(signal.index[ks], tracker.index[kt], return_indices=True)
        if common.size:
            edges = np.concatenate([[0], np.flatnonzero(np.diff(common) != 1) + 1, [common.size]])
            k = int(np.argmax(np.diff(edges)))
            pa, pb = pa[edges[k]:edges[k + 1]], pb[edges[k]:edges[k + 1]]
        if pa.size < min_samples:
            raise RetrainError(f"session {seg.session_id}, {seg.phase} trial {seg.trial}: only {pa.size} samples with both "
                               f"{inputs.upper()} and the tracker (need {min_samples})")
        X = signal.values[ks][pa]
        Z = tracker.values[kt][pb][:, :3]
        out.append(SegmentData(seg, X, list(signal.channels), Z))
    return out
