"""Fitting and scoring on the lake's samples: the trainer's candidate fit and Table I's metrics.

:mod:`storage.retraining` plans a job (which sessions train, which judge) and reads the samples of
its segments (:class:`storage.retraining.SegmentData`); here the paper's fit (Section II) runs on the
training segments (:func:`fit_candidate`) and models are scored on the held-out ones
(:func:`score_model`, eqs. 26-27).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from shared.io.edf import channel_columns
from shared.pipeline import AcceptanceRule, DecoderModel, ModelRefused, PipelineConfig, decode_and_score, fit_model
from storage.retraining import RetrainError, SegmentData

__all__ = ["CandidateRefused", "fit_candidate", "score_model"]


class CandidateRefused(RetrainError):
    """The fit's acceptance rule refused the candidate (issue 15: a model that would run away)."""


def fit_candidate(data: Sequence[SegmentData], config: PipelineConfig, *, provenance: dict[str, Any] | None = None,
                  acceptance: AcceptanceRule | None = AcceptanceRule()) -> DecoderModel:
    """The paper's fit (Section II) on the training segments.

    EEG channel selection needs two recordings: a single training segment is split in halves.

    Raises
    ------
    RetrainError
        When the segments disagree on channels or the fit refuses the data (degenerate positions, ...).
    """
    if not data:
        raise RetrainError("no training data")
    labels = data[0].labels
    for d in data[1:]:
        if d.labels != labels:
            raise RetrainError(f"training sessions have different channels: {labels} vs {d.labels}")
    recordings = [(d.signals, d.positions) for d in data]
    if config.inputs == "eeg" and len(recordings) == 1:
        X, Z = recordings[0]
        half = X.shape[0] // 2
        recordings = [(X[:half], Z[:half]), (X[half:], Z[half:])]
    from threadpoolctl import threadpool_limits

    try:
        with threadpool_limits(limits=1, user_api="blas"):  # the trainer shares its host with live services
            return fit_model(recordings, labels, config, provenance=provenance, acceptance=acceptance)
    except ModelRefused as exc:
        raise CandidateRefused(str(exc)) from None
    except ValueError as exc:
        raise RetrainError(f"the fit failed: {exc}") from None


def _columns(model: DecoderModel, d: SegmentData) -> np.ndarray:
    columns, missing = channel_columns(d.labels, model.channels)
    if missing:
        raise RetrainError(f"session {d.segment.session_id} lacks channel(s) {', '.join(missing)} the model needs")
    return d.signals[:, columns]


def score_model(model: DecoderModel, data: Sequence[SegmentData]) -> list[dict[str, Any]]:
    """Table I's metrics (eqs. 26-27) of ``model`` on each segment, decoded from its first sample.

    Returns per segment ``{"session_id", "phase", "trial", "cc": {x,y,z}, "rmse_cm": {x,y,z}, "samples"}``.
    """
    out = []
    for d in data:
        X = _columns(model, d)
        _, m = decode_and_score(model, X, d.positions)
        out.append({"session_id": d.segment.session_id, "phase": d.segment.phase, "trial": d.segment.trial,
                    "cc": m["cc"], "rmse_cm": m["rmse_cm"], "samples": int(X.shape[0])})
    return out
