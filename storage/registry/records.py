"""The registry's rows as records: models, promotions and jobs, their errors and vocabularies.

Pure data: no catalog, no files, no bus.  Every record has ``to_dict`` (JSON-ready, NaN as None)
and ``from_dict`` (unknown keys ignored), the form it travels in between the registry's owner and
its clients (:mod:`storage.registry.client`).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from shared.live.models import model_version
from shared.metrics import AXES
from shared.model_file import loads_model
from storage.catalog import CatalogError
from storage.lake import LakeError, check_name

__all__ = [
    "MODELS_DIR",
    "PROMOTIONS_FILE",
    "INPUTS",
    "TRIGGERS",
    "JOB_STATES",
    "ACTIVE_STATES",
    "OUTCOMES",
    "SCORE_ROLES",
    "RegistryError",
    "PromotionConflict",
    "ModelEntry",
    "Promotion",
    "Job",
    "mean_metrics",
    "model_announcement",
]

MODELS_DIR = "_models"  # a subject folder starts with a letter or digit, so this never collides
PROMOTIONS_FILE = "promotions.jsonl"
INPUTS = ("eeg", "emg")
TRIGGERS = ("schedule", "drift", "request")
JOB_STATES = ("queued", "running", "done", "failed")
ACTIVE_STATES = ("queued", "running")
OUTCOMES = ("promoted", "refused", "unchanged", "superseded")
SCORE_ROLES = ("candidate", "current", "monitor")


class RegistryError(CatalogError):
    """A registry request that cannot be done (unknown model or job, wrong state), said in one line."""


class PromotionConflict(RegistryError):
    """The current model changed while a job ran: its comparison no longer holds."""


def check_inputs(inputs: str) -> str:
    if inputs not in INPUTS:
        raise RegistryError(f"inputs must be one of {', '.join(INPUTS)}, got {inputs!r}")
    return inputs


def check_subject(subject: str) -> str:
    try:
        return check_name(subject, "subject")
    except LakeError as exc:
        raise RegistryError(str(exc)) from None


def mean_metrics(metrics: Sequence[dict[str, dict[str, float]]]) -> dict[str, Any]:
    """Per-axis means of several :func:`shared.metrics.axis_metrics` results, and their overall means.

    Returns ``{"cc": {x, y, z}, "rmse_cm": {x, y, z}, "trials": n, "cc_mean": .., "rmse_cm_mean": ..}``
    (NaN CCs of a constant trajectory are left out of the means).
    """
    import numpy as np

    if not metrics:
        raise ValueError("mean_metrics needs at least one trial's metrics")
    out: dict[str, Any] = {"trials": len(metrics)}
    for key in ("cc", "rmse_cm"):
        per_axis = {}
        for ax in AXES:
            values = np.array([m[key][ax] for m in metrics], dtype=np.float64)
            values = values[np.isfinite(values)]
            per_axis[ax] = float(values.mean()) if values.size else float("nan")
        out[key] = per_axis
        finite = [v for v in per_axis.values() if np.isfinite(v)]
        out[f"{key}_mean"] = float(np.mean(finite)) if finite else float("nan")
    return out


def model_announcement(payload: bytes, *, subject: str = "", trained_on_session: str = "") -> Any:
    """A :class:`ModelAnnouncement` carrying a model file's exact bytes (its version is their hash).

    Unlike :func:`shared.live.models.announcement`, nothing is re-serialised, so the version on the bus
    is the registry's.
    """
    from shared import messages
    from shared.live.models import MEDIA_TYPE

    model = loads_model(payload)
    msg = messages.ModelAnnouncement(
        model_version=model_version(payload), sha256=hashlib.sha256(payload).hexdigest(), subject=subject,
        trained_on_session=trained_on_session, n_inputs=model.pca.n_components, n_outputs=3,
        order=model.system.order, model=payload, media_type=MEDIA_TYPE,
    )
    return msg


def clean(value: Any) -> Any:
    """NaN and infinity as None, recursively (JSON and DuckDB both want that)."""
    if isinstance(value, float) and (value != value or value in (float("inf"), float("-inf"))):
        return None
    if isinstance(value, dict):
        return {k: clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v) for v in value]
    return value


def to_json(value: Any) -> str | None:
    """A JSON column's text (NaN as null), or None."""
    return None if value is None else json.dumps(clean(value), sort_keys=True)


def us(ns: int | None) -> int | None:
    """ns since the epoch as the µs ``make_timestamptz`` takes."""
    return None if ns is None else int(ns) // 1000


@dataclass
class ModelEntry:
    """One registered model (a row of ``registry_models``); times in ns since the epoch."""

    model_version: str
    subject: str
    inputs: str
    training_sessions: list[str]
    validation_sessions: list[str]
    hyperparameters: dict[str, Any]
    model_order: int | None
    n_inputs: int | None
    channels: list[str]
    validation_cc: float | None
    validation_rmse_m: float | None
    validation: dict[str, Any] | None
    file: str
    sha256: str
    bytes: int
    trained_ns: int | None
    registered_ns: int
    job_id: str | None
    source: str

    def to_dict(self) -> dict[str, Any]:
        return clean(asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelEntry:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


@dataclass
class Promotion:
    """One promotion (a row of ``registry_promotions``)."""

    subject: str
    inputs: str
    seq: int
    model_version: str
    previous_version: str | None
    promoted_ns: int
    reason: str
    job_id: str | None
    changed: bool = True  # False when the model was already current (nothing was written)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Promotion:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


@dataclass
class Job:
    """One retraining job (a row of ``training_jobs``); times in ns since the epoch."""

    job_id: str
    subject: str
    inputs: str
    trigger_kind: str
    reason: str
    dedupe_key: str | None
    state: str
    outcome: str | None
    requested_by: str
    trainer: str | None
    parameters: dict[str, Any]
    queued_ns: int
    started_ns: int | None
    finished_ns: int | None
    seconds: float | None
    current_version: str | None
    candidate_version: str | None
    current_cc: float | None
    candidate_cc: float | None
    training_sessions: list[str] = field(default_factory=list)
    holdout_sessions: list[str] = field(default_factory=list)
    error: str | None = None
    detail: dict[str, Any] = field(default_factory=dict)

    @property
    def finished(self) -> bool:
        return self.state in ("done", "failed")

    def to_dict(self) -> dict[str, Any]:
        return clean(asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Job:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})
